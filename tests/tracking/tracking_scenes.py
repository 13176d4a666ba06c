"""Test scenes: random textures with known motion, and short simulated-world sequences."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache, partial

import cv2
import numpy as np

from lab.evaluation.metrics import path_errors_mm
from mocks.world import StereoWorld, WorldConfig
from protocol.records import FrameMeta, StereoFrame
from protocol.trajectory import (
    STAGE_AXES,
    Rotation,
    TrajectorySpec,
    as_rotation,
    generate_trajectory,
)  # fmt: skip

FPS = 30.0


def texture(shape: tuple[int, int], seed: int = 0, sigma: float = 1.5) -> np.ndarray:
    """A blurred random grey texture (uint8) with detail at several scales."""
    rng = np.random.default_rng(seed)
    h, w = shape
    out = np.zeros((h, w), np.float32)
    for scale in (1, 4, 16):
        small = rng.random((h // scale + 2, w // scale + 2)).astype(np.float32)
        out += cv2.resize(small, (w + 2 * scale, h + 2 * scale))[
            scale : scale + h, scale : scale + w
        ]
    out = cv2.GaussianBlur(out, (0, 0), sigma)
    out = (out - out.min()) / (out.max() - out.min())
    return (40 + 175 * out).astype(np.uint8)


def shifted(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """`image` moved by (dx, dy) pixels (content at x appears at x + dx), sub-pixel."""
    M = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    return cv2.warpAffine(
        image, M, image.shape[1::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
    )


@dataclass
class Sequence:
    """Rendered raw stereo frames with the target's camera-frame truth per frame."""

    world: StereoWorld
    frames: list[StereoFrame]
    truth_cam_mm: np.ndarray
    axes: tuple[int, ...]


def occluded_square(
    back_levels: tuple[float, float] = (0.0, 255.0),
    front_levels: tuple[float, float] = (0.0, 255.0),
) -> tuple[np.ndarray, np.ndarray]:
    """A rectified grey pair (120 x 400): a background at 20 px disparity and a nearer square
    (left columns 150..250) at 40 px that hides left columns 130..150 from the right view.
    Textures are uniform noise between the given grey levels, blurred a little."""
    rng = np.random.default_rng(5)

    def noise(shape: tuple[int, int], levels: tuple[float, float]) -> np.ndarray:
        lo, hi = levels
        return cv2.GaussianBlur((rng.random(shape) * (hi - lo) + lo).astype(np.uint8), (0, 0), 1.0)

    back, front = noise((120, 400), back_levels), noise((120, 100), front_levels)
    left = back.copy()
    left[:, 150:250] = front
    right = shifted(back, -20.0, 0.0)
    right[:, 110:210] = front
    return left, right


@lru_cache(maxsize=2)
def world(phantom: str = "tissue") -> StereoWorld:
    """The simulated world with blur and sensor noise on (cached)."""
    return StereoWorld(WorldConfig(phantom=phantom, seed=0, blur=True, noise_sigma=2.0))


def camera_axes(w: StereoWorld) -> Rotation:
    """The camera's axes in the robot frame, from the world's true camera-to-robot transform:
    the stages move along them, as in the lab's protocol."""
    return as_rotation(np.asarray(w.truth.T_robot_cam)[:3, :3])


@lru_cache(maxsize=8)
def sequence(
    stage: str, speed_mm_s: float, duration_s: float, phantom: str = "tissue", seed: int = 1
) -> Sequence:
    """Frames at 30 FPS along a random trajectory of the stage (cached per argument set)."""
    w = world(phantom)
    spec = TrajectorySpec(
        stage=stage, speed_mm_s=speed_mm_s, duration_s=duration_s, seed=seed,
        R_robot_cam=camera_axes(w),
    )  # fmt: skip
    traj = generate_trajectory(spec)
    pose_at = partial(traj.pose_at, w.home_pose)

    frames, truth = [], []
    for i in range(round(duration_s * FPS)):
        t_s = i / FPS
        left, right = w.render(pose_at, t_s)
        frames.append(StereoFrame(left, right, FrameMeta(i, t_s, t_s, i, i)))
        truth.append(w.target_cam_mm(pose_at(t_s)))
    return Sequence(w, frames, np.array(truth), STAGE_AXES[stage])


def paper_error_mm(
    tracked_cam_mm: np.ndarray, truth_cam_mm: np.ndarray, axes: tuple[int, ...]
) -> float:
    """The paper's metric on camera-frame paths: initial positions subtracted, mean Euclidean
    distance over the moved camera axes (the scenes move along the camera's axes)."""
    return float(np.mean(path_errors_mm(tracked_cam_mm, truth_cam_mm, axes)))
