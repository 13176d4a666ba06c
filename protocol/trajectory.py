"""Randomized constant-speed trajectories inside a box, with bounded acceleration at turns.

A trajectory is a chain of random waypoints inside the box. In 2D and 3D, each corner is
replaced by a circular fillet of radius v^2 / a_max, so the path speed stays constant and the
centripetal acceleration stays within the limit. A 1D (Z-only) path cannot turn, so it stops
and reverses at each waypoint with a trapezoidal speed profile, ramping at 0.9 a_max. Every
path starts at the box centre at rest and ends at rest after exactly `duration_s`. The box and
the stage's axes are the camera's where the spec gives its orientation (`R_robot_cam`, as the
paper's stages mean depth and the image plane), else the robot base's; positions are always in
the robot base frame.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from protocol.pose import Pose

Stage = Literal["z", "xy", "xyz"]
Vector3 = tuple[float, float, float]
Rotation = tuple[Vector3, Vector3, Vector3]


def as_rotation(matrix: object) -> Rotation:
    """A 3x3 matrix (array or nested lists, as JSON gives) as the specs' tuple of float rows."""
    R = np.asarray(matrix, dtype=float).reshape(3, 3)
    return tuple(tuple(float(v) for v in row) for row in R)  # type: ignore[return-value]


STAGE_AXES: dict[str, tuple[int, ...]] = {"z": (2,), "xy": (0, 1), "xyz": (0, 1, 2)}
_STAGE_CODE = {"z": 1, "xy": 2, "xyz": 3}
_DS_MM = 0.02  # arclength resolution of the dense path
_MAX_WAYPOINTS = 1_000_000  # a path needing more stops than this is refused, not built


def check_box_mm(box_mm: tuple[float, float, float]) -> tuple[float, float, float]:
    """`box_mm` as it is if every side is finite and positive (mm), else a ValueError."""
    if any(not (math.isfinite(side) and side > 0.0) for side in box_mm):
        raise ValueError(f"box_mm sides must be finite and positive (mm), got {box_mm}")
    return box_mm


class TrajectorySpec(BaseModel):
    """What a randomized trajectory must be: stage, speed, duration, box and seed."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    stage: Stage = "xyz"
    speed_mm_s: float = Field(default=50.0, gt=0, le=500)
    duration_s: float = Field(default=30.0, gt=0, le=3600)
    box_mm: tuple[float, float, float] = (30.0, 30.0, 30.0)
    centre_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    max_accel_mm_s2: float = Field(default=2000.0, gt=0)
    seed: int = Field(default=0, ge=0)
    R_robot_cam: Rotation | None = Field(
        default=None,
        description="the camera's axes in the robot base frame (columns): the stage moves along "
        "them, so that z is depth; None: along the robot base axes",
    )

    @field_validator("box_mm")
    @classmethod
    def _box(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        return check_box_mm(v)

    @field_validator("R_robot_cam")
    @classmethod
    def _rotation(cls, v: Rotation | None) -> Rotation | None:
        if v is not None:
            R = np.asarray(v, dtype=float)
            if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
                raise ValueError("R_robot_cam must be a rotation matrix (orthonormal, det +1)")
        return v

    @property
    def axes(self) -> tuple[int, ...]:
        """Indices of the axes this stage moves."""
        return STAGE_AXES[self.stage]


@dataclass(frozen=True)
class Trajectory:
    """Positions (mm, robot base frame) sampled on a time grid starting at 0 s."""

    t_s: np.ndarray
    position_mm: np.ndarray
    cruise: np.ndarray
    spec: TrajectorySpec | None = None

    @property
    def duration_s(self) -> float:
        """Time of the last sample."""
        return float(self.t_s[-1])

    def position_at(self, t_s: float | np.ndarray) -> np.ndarray:
        """Linearly interpolated position at time(s) `t_s`, clamped to the ends."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        out = np.stack([np.interp(t, self.t_s, self.position_mm[:, k]) for k in range(3)], axis=1)
        return out[0] if np.ndim(t_s) == 0 else out

    def pose_at(self, home: Pose, t_s: float) -> Pose:
        """The tool pose at `t_s`: `home` moved by the path's offset, its orientation kept."""
        return home.with_position(home.position + self.position_at(t_s))

    def resample(self, rate_hz: float) -> Trajectory:
        """The same path on a uniform grid at `rate_hz` (last sample at the end time)."""
        n = int(np.floor(self.duration_s * rate_hz + 1e-9)) + 1
        t = np.arange(n) / rate_hz
        if t[-1] < self.duration_s - 1e-9:
            t = np.append(t, self.duration_s)
        cruise = np.interp(t, self.t_s, self.cruise.astype(float)) > 0.5
        return Trajectory(t, self.position_at(t), cruise, self.spec)

    def velocity_mm_s(self) -> np.ndarray:
        """Finite-difference velocity (N,3)."""
        return np.gradient(self.position_mm, self.t_s, axis=0)

    def shifted(self, offset_mm: np.ndarray) -> Trajectory:
        """The same trajectory translated by `offset_mm`."""
        return Trajectory(
            self.t_s, self.position_mm + np.asarray(offset_mm), self.cruise, self.spec
        )


def _waypoints_1d(
    rng: np.random.Generator, half: float, length_needed: float, what: str = "the path"
) -> list[np.ndarray]:
    """Random stops in [-half, half], each at least `half` from the one before: long strokes, so
    most of a Z run is at cruise speed. From the centre only the two faces are that far. Every
    stroke adds at least `half`, so the stops needed are bounded; `what` names the path in the
    ValueError raised where they would be unbounded or too many."""
    if not (math.isfinite(half) and half > 0.0 and math.isfinite(length_needed)):
        raise ValueError(f"{what}: cannot make progress with half-stroke {half} mm")
    max_points = math.ceil(length_needed / half) + 2
    if max_points > _MAX_WAYPOINTS:
        raise ValueError(
            f"{what}: {max_points} stops of {half:g} mm needed, over {_MAX_WAYPOINTS}: "
            "the box is too small for the speed and duration"
        )
    points = [np.zeros(1)]
    total = 0.0
    while total < length_needed:
        if len(points) > max_points:
            raise ValueError(f"{what}: the strokes make no progress")
        at = float(points[-1][0])
        if at > 0.0:
            target = rng.uniform(-half, at - half)
        elif at < 0.0:
            target = rng.uniform(at + half, half)
        else:
            target = half if rng.random() < 0.5 else -half
        total += abs(target - at)
        points.append(np.array([target]))
    return points


def _fillet_tangent(a: np.ndarray, b: np.ndarray, c: np.ndarray, radius: float) -> float:
    """Length along each leg that a fillet of `radius` at corner a-b-c takes."""
    prev, seg = b - a, c - b
    cos_turn = float(np.clip(prev @ seg / (np.linalg.norm(prev) * np.linalg.norm(seg)), -1.0, 1.0))
    return float(radius * np.tan(np.arccos(cos_turn) / 2.0))


def _waypoints_nd(
    rng: np.random.Generator, half: np.ndarray, radius: float, length_needed: float
) -> list[np.ndarray]:
    """Random waypoints whose corners all admit a fillet of `radius` (backtracks when cornered)."""
    points = [np.zeros(len(half))]
    tangents = [0.0]  # leg length each waypoint's fillet takes
    min_len = 0.4 * float(np.min(2 * half))
    total, failures = 0.0, 0
    while total < length_needed:
        for _ in range(200):
            cand = rng.uniform(-half, half)
            seg_len = float(np.linalg.norm(cand - points[-1]))
            if seg_len < min_len:
                continue
            tangent = 0.0
            if len(points) >= 2:
                prev_len = float(np.linalg.norm(points[-1] - points[-2]))
                tangent = _fillet_tangent(points[-2], points[-1], cand, radius)
                if tangent + tangents[-2] > prev_len or tangent > 0.6 * seg_len:
                    continue
            tangents[-1] = tangent
            points.append(cand)
            tangents.append(0.0)
            total += seg_len
            break
        else:
            failures += 1
            if failures > 500:
                raise ValueError(
                    f"cannot fit turns of radius {radius:.1f} mm in the box: "
                    "lower the speed or raise max_accel_mm_s2"
                )
            if len(points) > 2:
                total -= float(np.linalg.norm(points[-1] - points[-2]))
                points.pop()
                tangents.pop()
                tangents[-1] = 0.0
    return points


def _dense_filleted(points: list[np.ndarray], radius: float) -> np.ndarray:
    """Dense polyline (spacing about _DS_MM) through the waypoints with filleted corners."""
    pieces: list[np.ndarray] = []
    start = points[0]
    for k in range(1, len(points)):
        corner = points[k]
        if k == len(points) - 1:
            end_line = corner
            arc = None
        else:
            u1 = corner - points[k - 1]
            u1 /= np.linalg.norm(u1)
            u2 = points[k + 1] - corner
            u2 /= np.linalg.norm(u2)
            turn = float(np.arccos(np.clip(u1 @ u2, -1.0, 1.0)))
            if turn < 1e-6 or turn > np.pi - 1e-6 or radius <= 0.0:
                end_line, arc = corner, None  # straight on, or a cusp where the path stops
            else:
                tangent = radius * np.tan(turn / 2.0)
                end_line = corner - u1 * tangent
                normal = u2 - (u1 @ u2) * u1
                normal /= np.linalg.norm(normal)
                centre = end_line + normal * radius
                n_arc = max(int(np.ceil(radius * turn / _DS_MM)), 2)
                phi = np.linspace(0.0, turn, n_arc + 1)[1:]
                arc = (
                    centre
                    - np.outer(np.cos(phi), normal) * radius
                    + np.outer(np.sin(phi), u1) * radius
                )
        seg_len = float(np.linalg.norm(end_line - start))
        n_line = max(int(np.ceil(seg_len / _DS_MM)), 1)
        frac = np.linspace(0.0, 1.0, n_line + 1)[:, None]
        line = start + frac * (end_line - start)
        pieces.append(line if not pieces else line[1:])
        if arc is not None:
            pieces.append(arc)
            start = arc[-1]
        else:
            start = end_line
    return np.concatenate(pieces, axis=0)


def _speed_limit(s: np.ndarray, stops: np.ndarray, v: float, a: float) -> np.ndarray:
    """Speed along arclength with rest at each stop and trapezoidal ramps at `a`."""
    idx = np.searchsorted(stops, s, side="right")
    prev_stop = stops[np.clip(idx - 1, 0, len(stops) - 1)]
    next_stop = stops[np.clip(idx, 0, len(stops) - 1)]
    next_stop = np.where(idx >= len(stops), s, next_stop)
    up = np.sqrt(2.0 * a * np.maximum(s - prev_stop, 0.0))
    down = np.sqrt(2.0 * a * np.maximum(next_stop - s, 0.0))
    return np.minimum(v, np.minimum(up, down))


def _step_times(s: np.ndarray, speed: np.ndarray, accel_mm_s2: float) -> np.ndarray:
    """Time of each step between arclength samples: constant acceleration within it; a step
    that starts and ends at rest (a stroke shorter than the sampling) speeds up and slows down
    at `accel`."""
    ds = np.diff(s)
    mean_v = 0.5 * (speed[1:] + speed[:-1])
    at_rest = mean_v < 1e-9
    return np.where(
        at_rest,
        2.0 * np.sqrt(ds / accel_mm_s2),
        ds / np.where(at_rest, 1.0, mean_v),
    )


def _time_along(s: np.ndarray, speed: np.ndarray, accel_mm_s2: float) -> np.ndarray:
    """Time at each arclength sample (see `_step_times`)."""
    return np.concatenate([[0.0], np.cumsum(_step_times(s, speed, accel_mm_s2))])


def _arclength_at(
    t: np.ndarray, t_grid: np.ndarray, s_grid: np.ndarray, v_grid: np.ndarray
) -> np.ndarray:
    """Arclength at times `t`, with constant acceleration inside each grid cell (exact on ramps)."""
    i = np.clip(np.searchsorted(t_grid, t, side="right") - 1, 0, len(t_grid) - 2)
    tau = np.clip(t - t_grid[i], 0.0, None)
    dt = np.maximum(t_grid[i + 1] - t_grid[i], 1e-15)
    acc = (v_grid[i + 1] - v_grid[i]) / dt
    return np.minimum(s_grid[i] + v_grid[i] * tau + 0.5 * acc * tau**2, s_grid[i + 1])


def generate_trajectory(spec: TrajectorySpec, rate_hz: float = 250.0) -> Trajectory:
    """A randomized trajectory for `spec`, sampled at `rate_hz`; same spec, same path."""
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, _STAGE_CODE[spec.stage]]))
    axes = spec.axes
    half = np.asarray(spec.box_mm, dtype=float)[list(axes)] / 2.0
    v, a = spec.speed_mm_s, spec.max_accel_mm_s2
    length_needed = v * spec.duration_s * 2.0 + 4 * float(np.max(half))
    # Centripetal acceleration at a fillet: at most 0.9 a_max; at least 2 mm radius so a corner stays a curve.
    radius = max(v * v / (0.9 * a), 2.0)
    if len(axes) == 1:
        what = f"{spec.stage} path at {v:g} mm/s in box {spec.box_mm} mm, seed {spec.seed}"
        points = _waypoints_1d(rng, float(half[0]), length_needed, what)
        dense = _dense_filleted(points, radius)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
        waypoint_s = np.cumsum(
            [0.0] + [abs(float(p[0] - q[0])) for q, p in itertools.pairwise(points)]
        )
        directions = np.sign(np.diff([p[0] for p in points]))
        reversals = [
            waypoint_s[k] for k in range(1, len(points) - 1) if directions[k - 1] != directions[k]
        ]
        cusps = np.asarray(reversals)
    else:
        points = _waypoints_nd(rng, half, radius, length_needed)
        dense = _dense_filleted(points, radius)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
        cusps = np.zeros(0)

    # Tangential ramps in 2D/3D leave room for the centripetal part: |a| <= sqrt(0.4^2 + 0.9^2) a_max.
    # A Z path's reversals ramp at 0.9 a_max, as its fillets would: a margin for the sampling.
    a_ramp = 0.9 * a if len(axes) == 1 else 0.4 * a

    # The time to reach s_end and stop there. A stop at s_end lowers the speed only within a
    # braking distance before it (the speed is the least of the start, cusp and end ramps), so
    # the times along the whole path, with its start and cusps, serve up to there and only the
    # tail is recomputed for each candidate end: the same numbers as timing the cut path anew.
    speed_all = _speed_limit(s, np.concatenate([[0.0], cusps, [np.inf]]), v, a_ramp)
    t_all = _time_along(s, speed_all, a_ramp)
    brake_mm = 1.01 * v * v / (2.0 * a_ramp) + 1.0

    def end_time(s_end: float) -> float:
        n = int(np.searchsorted(s, s_end, side="left"))  # the samples before s_end
        k = max(int(np.searchsorted(s, s_end - brake_mm, side="left")) - 1, 0)
        s_tail = np.append(s[k:n], s_end)
        to_end = np.sqrt(2.0 * a_ramp * np.maximum(s_end - s_tail, 0.0))
        speed = np.minimum(np.append(speed_all[k:n], 0.0), to_end)
        dt = _step_times(s_tail, speed, a_ramp)
        return float(np.cumsum(np.concatenate([[t_all[k]], dt]))[-1])

    lo, hi = 0.0, float(s[-1])
    if end_time(hi) < spec.duration_s:
        raise ValueError("internal: generated path too short for the duration")
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if end_time(mid) < spec.duration_s else (lo, mid)
    s_end = 0.5 * (lo + hi)
    keep = s < s_end
    s_cut = np.append(s[keep], s_end)
    local = np.vstack(
        [dense[keep], [np.interp(s_end, s, dense[:, k]) for k in range(dense.shape[1])]]
    )
    stops = np.concatenate([[0.0], cusps[cusps < s_end], [s_end]])
    speed = _speed_limit(s_cut, stops, v, a_ramp)
    t_dense = _time_along(s_cut, speed, a_ramp)
    t_dense *= spec.duration_s / t_dense[-1]  # remove the bisection's last nanoseconds

    n = int(np.floor(spec.duration_s * rate_hz + 1e-9)) + 1
    t = np.arange(n) / rate_hz
    if t[-1] < spec.duration_s - 1e-9:
        t = np.append(t, spec.duration_s)
    s_t = _arclength_at(t, t_dense, s_cut, speed)
    offset = np.zeros((len(t), 3))
    for j, axis in enumerate(axes):
        offset[:, axis] = np.interp(s_t, s_cut, local[:, j])
    if spec.R_robot_cam is not None:
        offset = offset @ np.asarray(spec.R_robot_cam, dtype=float).T
    position = np.asarray(spec.centre_mm, dtype=float) + offset
    cruise = np.interp(s_t, s_cut, speed) >= 0.999 * v
    return Trajectory(t, position, cruise, spec)
