"""The mock arm's actual TCP pose history in a shared-memory ring, readable from another process.

The controller process writes one row per cycle: host time.monotonic(), position (mm) and
quaternion (w, x, y, z). The parent reads it to render mock cameras at the arm's actual pose.
"""

from __future__ import annotations

from multiprocessing import shared_memory

import numpy as np

from protocol.pose import Pose

_COLS = 8  # t_s, x, y, z, qw, qx, qy, qz
_HEADER_BYTES = 8  # int64 count of rows ever written


class PoseRing:
    """A fixed-size ring of timestamped poses over a named shared-memory block."""

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool):
        self._shm = shm
        self._owner = owner
        self.capacity = (shm.size - _HEADER_BYTES) // (_COLS * 8)
        self._count = np.ndarray((1,), dtype=np.int64, buffer=shm.buf, offset=0)
        self._rows = np.ndarray(
            (self.capacity, _COLS), dtype=np.float64, buffer=shm.buf, offset=_HEADER_BYTES
        )

    @classmethod
    def create(cls, capacity: int) -> PoseRing:
        """A new ring (the creator unlinks it on close)."""
        shm = shared_memory.SharedMemory(create=True, size=_HEADER_BYTES + capacity * _COLS * 8)
        ring = cls(shm, owner=True)
        ring._count[0] = 0
        return ring

    @classmethod
    def attach(cls, name: str) -> PoseRing:
        """Open an existing ring by name."""
        return cls(shared_memory.SharedMemory(name=name), owner=False)

    @property
    def name(self) -> str:
        """The shared-memory block's name, to attach from another process."""
        return self._shm.name

    def append(self, t_s: float, position_mm: np.ndarray, quat_wxyz: np.ndarray) -> None:
        """Write one row, then publish it by bumping the count."""
        n = int(self._count[0])
        row = self._rows[n % self.capacity]
        row[0] = t_s
        row[1:4] = position_mm
        row[4:8] = quat_wxyz
        self._count[0] = n + 1

    def snapshot(self) -> np.ndarray:
        """All published rows still in the ring, oldest first, as a copy (M, 8)."""
        n = int(self._count[0])
        if n <= self.capacity:
            return self._rows[:n].copy()
        start = n % self.capacity
        # leave out the slot the writer may be filling next
        out = np.concatenate([self._rows[start:], self._rows[:start]])
        return out[1:]

    def close(self) -> None:
        """Detach; the owner also removes the block."""
        del self._count, self._rows
        self._shm.close()
        if self._owner:
            self._shm.unlink()


class ActualPoseHistory:
    """Read side for the parent process: the arm's actual pose at a host-monotonic time."""

    def __init__(self, ring: PoseRing):
        self._ring = ring

    def samples(self) -> np.ndarray:
        """Rows (t_s, x, y, z, qw, qx, qy, qz) currently held, oldest first."""
        return self._ring.snapshot()

    def actual_pose_at(self, t_s: float) -> Pose:
        """Pose at host time `t_s`: position interpolated linearly, orientation of the nearer row."""
        rows = self._ring.snapshot()
        if len(rows) == 0:
            raise LookupError("the mock UR controller has not recorded any pose yet")
        t = rows[:, 0]
        k = int(np.searchsorted(t, t_s))
        if k <= 0:
            return Pose.from_position(rows[0, 1:4], tuple(rows[0, 4:8]))
        if k >= len(rows):
            return Pose.from_position(rows[-1, 1:4], tuple(rows[-1, 4:8]))
        t0, t1 = t[k - 1], t[k]
        w = 0.0 if t1 <= t0 else (t_s - t0) / (t1 - t0)
        p = (1.0 - w) * rows[k - 1, 1:4] + w * rows[k, 1:4]
        q = rows[k - 1, 4:8] if w < 0.5 else rows[k, 4:8]
        return Pose.from_position(p, tuple(q))
