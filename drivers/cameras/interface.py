"""The stereo camera interface that real grabbers, mocks and replays all satisfy."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol, runtime_checkable

from drivers.cameras.errors import StreamEndedError
from drivers.cameras.pairing import PairingStats
from protocol.records import StereoFrame


@runtime_checkable
class StereoCamera(Protocol):
    """A source of paired left/right frames on the host monotonic clock."""

    fps: float

    def read(self, timeout_s: float | None = None) -> StereoFrame:
        """The next pair; raises NoFramesError after `timeout_s`, StreamEndedError at the end."""
        ...

    def stats(self) -> PairingStats:
        """Pairs, drops and skew so far."""
        ...

    def discard_queued(self) -> None:
        """Drop the pairs captured so far, so the next read shows the present (after a move)."""
        ...

    def close(self) -> None:
        """Stop capturing and release the devices."""
        ...


def iter_frames(
    camera: StereoCamera, count: int | None = None, timeout_s: float | None = None
) -> Iterator[StereoFrame]:
    """Pairs from `camera` until `count` pairs or the end of a finite stream."""
    n = 0
    while count is None or n < count:
        try:
            yield camera.read(timeout_s)
        except StreamEndedError:
            return
        n += 1
