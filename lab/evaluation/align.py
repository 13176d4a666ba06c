"""Put tracked and ground-truth samples on one clock and make both paths relative to their start."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from lab.evaluation.run import RunData
from protocol.calibration import CameraToRobot


@dataclass(frozen=True)
class AlignedPaths:
    """Displacements from the first valid tracked sample at the tracked frames' times: robot
    frame, or the camera's axes after `in_camera_axes`."""

    t_s: np.ndarray
    tracked_mm: np.ndarray
    truth_mm: np.ndarray
    n_frames: int
    n_valid: int

    def in_camera_axes(self, R_robot_cam: np.ndarray) -> AlignedPaths:
        """Both paths expressed along the camera's axes (`R_robot_cam`: those axes as columns
        in the robot frame), where a stage moved along them."""
        R = np.asarray(R_robot_cam, dtype=float)
        return replace(self, tracked_mm=self.tracked_mm @ R, truth_mm=self.truth_mm @ R)


def truth_at(run: RunData, t_s: np.ndarray) -> np.ndarray:
    """Ground-truth positions linearly interpolated at host times `t_s` (inside its time span)."""
    return np.stack(
        [np.interp(t_s, run.truth_t_s, run.truth_position_mm[:, k]) for k in range(3)], axis=1
    )


def align(run: RunData, cam_to_robot: CameraToRobot, video_latency_s: float = 0.0) -> AlignedPaths:
    """Tracked displacements mapped into the robot frame next to the true ones at the same instants.

    `video_latency_s` is how much later a frame is stamped than the scene it shows: the frame
    stamped t is compared with the robot at t - video_latency_s. Frames that are invalid or fall
    outside the ground truth's time span are dropped (never extrapolated).
    """
    t_scene = run.track_t_s - video_latency_s
    inside = (t_scene >= run.truth_t_s[0]) & (t_scene <= run.truth_t_s[-1])
    keep = run.track_valid & inside & np.all(np.isfinite(run.track_position_cam_mm), axis=1)
    t = t_scene[keep]
    if len(t) == 0:
        empty = np.zeros((0, 3))
        return AlignedPaths(t, empty, empty, len(run.track_t_s), 0)
    cam = run.track_position_cam_mm[keep]
    tracked = cam_to_robot.apply_direction(cam - cam[0])
    truth = truth_at(run, t)
    return AlignedPaths(t, tracked, truth - truth[0], len(run.track_t_s), int(keep.sum()))
