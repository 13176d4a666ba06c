"""Stand-ins for the capture tests: a tiny stereo renderer, a trajectory pose source, a blob tracker."""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from protocol.pose import Pose
from protocol.records import StereoFrame, TrackSample
from protocol.trajectory import Trajectory

FOCAL_PX = 300.0
BASELINE_MM = 5.0
DEPTH_MM = 100.0
SIZE = (320, 240)
CENTRE_MM = np.array([400.0, 0.0, 300.0])


class TrajectoryPoseSource:
    """Follows a trajectory from host time `t0_s`; holds the ends."""

    def __init__(self, trajectory: Trajectory, t0_s: float = 0.0) -> None:
        self.trajectory = trajectory
        self.t0_s = t0_s

    def actual_pose_at(self, t_s: float) -> Pose:
        return Pose.from_position(self.trajectory.position_at(t_s - self.t0_s))


class BlobRenderer:
    """A bright disc at the pinhole projection of the flange position, over a fixed texture."""

    def __init__(self, radius_px: float = 6.0) -> None:
        rng = np.random.default_rng(1)
        noise = rng.integers(0, 60, (SIZE[1], SIZE[0], 3), dtype=np.uint8)
        self.background = cv2.GaussianBlur(noise, (9, 9), 0)
        self.radius_px = radius_px
        self.calls = 0
        self.requests: list[tuple[float, float]] = []  # (left, right) exposure times asked for

    def project(self, position_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(position_mm) - CENTRE_MM
        z = DEPTH_MM + p[2]
        cx, cy = SIZE[0] / 2, SIZE[1] / 2
        left = np.array([FOCAL_PX * p[0] / z + cx, FOCAL_PX * p[1] / z + cy])
        right = np.array([FOCAL_PX * (p[0] - BASELINE_MM) / z + cx, left[1]])
        return left, right

    def _draw(self, xy: np.ndarray) -> np.ndarray:
        image = self.background.copy()
        shift = 4
        centre = (round(xy[0] * 2**shift), round(xy[1] * 2**shift))
        r = round(self.radius_px * 2**shift)
        cv2.circle(image, centre, r, (255, 255, 255), -1, cv2.LINE_AA, shift)
        return image

    def render(
        self, pose_at: Callable[[float], Pose], t_s: float, t_right_s: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        self.calls += 1
        self.requests.append((t_s, t_s if t_right_s is None else t_right_s))
        left, _ = self.project(pose_at(t_s).position)
        _, right = self.project(pose_at(t_s if t_right_s is None else t_right_s).position)
        return self._draw(left), self._draw(right)


def blob_centroid(image: np.ndarray) -> np.ndarray:
    """Intensity-weighted centroid of the bright pixels (x, y)."""
    grey = image[..., 1].astype(float)
    w = np.clip(grey - 128.0, 0.0, None)
    ys, xs = np.indices(grey.shape)
    return np.array([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])


class BlobTracker3D:
    """A stand-in 3D tracker: blob centroids per eye, disparity to depth (camera mm)."""

    def initialize(self, frame: StereoFrame, points_xy: np.ndarray | None = None) -> TrackSample:
        return self.update(frame)[0]

    def update(self, frame: StereoFrame) -> list[TrackSample]:
        left, right = blob_centroid(frame.left), blob_centroid(frame.right)
        disparity = left[0] - right[0]
        z = FOCAL_PX * BASELINE_MM / disparity
        x = (left[0] - SIZE[0] / 2) * z / FOCAL_PX
        y = (left[1] - SIZE[1] / 2) * z / FOCAL_PX
        return [TrackSample(frame.meta.seq, frame.meta.t_left_s, (x, y, z), 1, 1)]

    def flush(self) -> list[TrackSample]:
        return []
