"""Put tracked and ground-truth samples on one clock and make both paths relative to their start."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from lab.evaluation.run import RunData
from protocol.calibration import CameraToRobot

log = logging.getLogger(__name__)

# A frame whose neighbouring robot samples lie further apart than this (and than 10 of the log's
# usual sample intervals, but at most MAX_TRUTH_GAP_S however sparse the log) falls in a gap of
# the log, where interpolation would invent the path. Where the robot stood still across the
# interval (the sample at rest before streaming starts, the tail polled after it: the samples
# on both sides, over as long again, within GAP_MOTION_MM), interpolation holds.
MIN_TRUTH_GAP_S = 0.05
MAX_TRUTH_GAP_S = 0.5
GAP_MOTION_MM = 0.1
# The robot moves from the last log sample within this of its first pose to the first sample
# within this of its last pose; before and after it stands still (the pose at rest before the
# stream, the pre-roll, the tail after it), and those frames are not compared.
REST_MM = 0.1
# The initial position both paths are made relative to: the median of the valid frames within
# this before the motion (the tracker's first frame, the pre-roll), where the robot stands still;
# the first compared frame where there are none.
REFERENCE_S = 0.5


@dataclass(frozen=True)
class AlignedPaths:
    """Displacements from the initial position (REFERENCE_S) at the tracked frames' times: robot
    frame, or the camera's axes after `in_camera_axes`. `n_frames` counts the frames that show
    the robot's motion (`motion_window`), `n_valid` those of them compared."""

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


def in_truth_gap(run: RunData, t_s: np.ndarray) -> np.ndarray:
    """True for host times `t_s` that fall in a gap of the robot log (see MIN_TRUTH_GAP_S)."""
    t_truth, p = run.truth_t_s, run.truth_position_mm
    limit = max(MIN_TRUTH_GAP_S, 10.0 * float(np.median(np.diff(t_truth))))
    limit = min(limit, MAX_TRUTH_GAP_S)
    unsafe = np.zeros(len(t_truth) - 1, bool)  # per interval between two samples
    for j in np.flatnonzero(np.diff(t_truth) > limit):
        unsafe[j] = not _at_rest_across(t_truth, p, int(j), limit)
    k = np.clip(np.searchsorted(t_truth, t_s, side="right"), 1, len(t_truth) - 1)
    return unsafe[k - 1]


def _at_rest_across(t_truth: np.ndarray, p: np.ndarray, j: int, window_s: float) -> bool:
    """Whether the robot stood still across the log's interval j (samples j, j+1): both ends
    within GAP_MOTION_MM, and every sample within `window_s` before and after it too (ends that
    match alone do not tell a robot at rest from one that went out and came back)."""
    first = int(np.searchsorted(t_truth, t_truth[j] - window_s, side="left"))
    last = int(np.searchsorted(t_truth, t_truth[j + 1] + window_s, side="right"))
    near = np.linalg.norm(p[first:last] - p[j], axis=1) <= GAP_MOTION_MM
    return bool(near.all())


def motion_window(run: RunData) -> tuple[float, float]:
    """Host-time span of the robot's motion in its log: from the last sample within REST_MM of
    the first pose to the first sample within REST_MM of the last one (the whole log if the
    robot never left its first pose)."""
    t, p = run.truth_t_s, run.truth_position_mm
    left_start = np.linalg.norm(p - p[0], axis=1) > REST_MM
    if not left_start.any():
        return float(t[0]), float(t[-1])
    short_of_end = np.linalg.norm(p - p[-1], axis=1) > REST_MM
    first = max(int(np.argmax(left_start)) - 1, 0)
    last = min(len(t) - int(np.argmax(short_of_end[::-1])), len(t) - 1)
    return float(t[first]), float(t[last])


def align(run: RunData, cam_to_robot: CameraToRobot, video_latency_s: float = 0.0) -> AlignedPaths:
    """Tracked displacements mapped into the robot frame next to the true ones at the same instants.

    `video_latency_s` is how much later a frame is stamped than the scene it shows: the frame
    stamped t is compared with the robot at t - video_latency_s. Only frames that show the
    robot's motion are compared (`motion_window`: not the robot at rest before or after it);
    among them, frames that are invalid or fall in a gap of the log are dropped (never
    interpolated across).
    """
    t_scene = run.track_t_s - video_latency_s
    t_first, t_last = motion_window(run)
    inside = (t_scene >= t_first) & (t_scene <= t_last)
    gap = inside & in_truth_gap(run, t_scene)
    if gap.any():
        log.warning(
            "run %s: %d frames fall in gaps of the robot log and are not compared",
            run.meta.run_id, int(gap.sum()),
        )  # fmt: skip
    usable = run.track_valid & np.all(np.isfinite(run.track_position_cam_mm), axis=1)
    keep = usable & inside & ~gap
    t = t_scene[keep]
    if len(t) == 0:
        empty = np.zeros((0, 3))
        return AlignedPaths(t, empty, empty, int(inside.sum()), 0)
    cam = run.track_position_cam_mm[keep]
    truth = truth_at(run, t)
    at_rest = usable & (t_scene < t_first) & (t_scene >= t_first - REFERENCE_S)
    if at_rest.any():  # one frame's error would otherwise offset the whole run
        cam_0 = np.median(run.track_position_cam_mm[at_rest], axis=0)
        truth_0 = np.median(truth_at(run, t_scene[at_rest]), axis=0)
    else:
        cam_0, truth_0 = cam[0], truth[0]
    tracked = cam_to_robot.apply_direction(cam - cam_0)
    return AlignedPaths(t, tracked, truth - truth_0, int(inside.sum()), int(keep.sum()))
