"""Stereo calibration driven by the robot: show the board at varied tilts and calibrate from the views."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from drivers.cameras.interface import StereoCamera
from lab.calibration.board import Board, detect_pair
from lab.calibration.devices import MovingRobot, settle_and_grab
from lab.calibration.stereo import StereoCalibrationResult, StereoView, calibrate_stereo
from lab.progress import Progress
from protocol.errors import ConfigError
from protocol.pose import Pose, matrix_to_quat, rotvec_to_matrix
from protocol.rig import SafetyLimits

log = logging.getLogger(__name__)


def tilted_poses(
    start: Pose,
    count: int,
    safety: SafetyLimits,
    pivot_tool_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
    *,
    max_tilt_rad: float = 0.5,
    max_roll_rad: float = 0.3,
    spread_mm: tuple[float, float, float] = (20.0, 20.0, 20.0),
    margin_mm: float = 5.0,
    seed: int = 0,
) -> list[Pose]:
    """`count` poses around `start`: tilted about the tool x/y axes, rolled about z, shifted.

    The rotations pivot about `pivot_tool_mm` (the board's centre in the flange frame), so the
    board stays in view however far it sits from the flange. Positions are clipped into the
    safety box shrunk by `margin_mm`; tilts alternate in sign on both axes so the set constrains
    the focal lengths and principal points.
    """
    if not safety.contains(start.position, margin_mm):
        raise ConfigError("start pose lies outside the safety workspace (with margin)")
    rng = np.random.default_rng(seed)
    lo = np.asarray(safety.workspace_min_mm) + margin_mm
    hi = np.asarray(safety.workspace_max_mm) - margin_mm
    R0 = start.rotation()
    pivot = np.asarray(pivot_tool_mm, dtype=float)
    poses = []
    for i in range(count):
        sign = np.array([1 if i % 2 == 0 else -1, 1 if (i // 2) % 2 == 0 else -1])
        tilt = sign * rng.uniform(0.3, 1.0, 2) * max_tilt_rad
        roll = rng.uniform(-max_roll_rad, max_roll_rad)
        R = R0 @ rotvec_to_matrix(np.array([tilt[0], tilt[1], roll]))
        p = start.position + R0 @ pivot - R @ pivot  # the pivot stays where it was
        p = p + rng.uniform(-0.5, 0.5, 3) * np.asarray(spread_mm)
        p = np.clip(p, lo, hi)
        poses.append(Pose.from_position(p, tuple(float(v) for v in matrix_to_quat(R))))
    return poses


def capture_views(
    robot: MovingRobot,
    camera: StereoCamera,
    poses: list[Pose],
    board: Board,
    *,
    speed_mm_s: float = 20.0,
    settle_s: float = 0.5,
    progress: Progress | None = None,
    sleep: Callable[[float], None] = time.sleep,
) -> tuple[list[StereoView], tuple[int, int]]:
    """Move to each pose, settle, grab a pair and detect the board; returns views and image size."""
    views = []
    size = (0, 0)
    for i, pose in enumerate(poses):
        robot.move_to(pose, speed_mm_s)
        frame = settle_and_grab(camera, settle_s, sleep)
        size = (frame.left.shape[1], frame.left.shape[0])
        left_px, right_px = detect_pair(frame.left, frame.right, board)
        views.append(StereoView(f"pose{i:03d}", left_px, right_px))
        if progress is not None:
            progress(i + 1, len(poses), views[-1].name)
    return views, size


def calibrate_stereo_with_robot(
    robot: MovingRobot,
    camera: StereoCamera,
    board: Board,
    safety: SafetyLimits,
    *,
    count: int = 20,
    pivot_tool_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
    speed_mm_s: float = 20.0,
    settle_s: float = 0.5,
    seed: int = 0,
    progress: Progress | None = None,
    sleep: Callable[[float], None] = time.sleep,
) -> StereoCalibrationResult:
    """Capture `count` board views tilted about the pivot, return to the start, and calibrate."""
    if speed_mm_s > safety.max_speed_mm_s:
        raise ConfigError(f"speed {speed_mm_s} mm/s exceeds safety.max_speed_mm_s")
    start = robot.current_pose().pose
    poses = tilted_poses(start, count, safety, pivot_tool_mm, seed=seed)
    views, size = capture_views(
        robot, camera, poses, board,
        speed_mm_s=speed_mm_s, settle_s=settle_s, progress=progress, sleep=sleep,
    )  # fmt: skip
    robot.move_to(start, speed_mm_s)
    log.info("captured %d views for stereo calibration", len(views))
    return calibrate_stereo(views, board, size)
