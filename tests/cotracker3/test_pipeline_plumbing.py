"""CoTracker3 inside the 3D pipeline (fixture weights: the numbers are meaningless, the plumbing is
not): frame order, timestamps, coordinate frames, and which image is the stereo 'video's frame 1."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mocks.world import StereoWorld, WorldConfig
from protocol.records import FrameMeta, StereoFrame
from tracking.classical import EpipolarMatcher
from tracking.cotracker3.backends import CoTrackerOnlineTracker, CoTrackerStereoMatcher
from tracking.geometry import StereoGeometry
from tracking.queries import centre_template, grid_points
from tracking.tracker3d import Tracker3D


def test_stereo_video_is_left_then_right(offline_model) -> None:
    seen: list[torch.Tensor] = []
    original = offline_model.forward

    def spy(*args, **kwargs):
        seen.append(kwargs["video"] if "video" in kwargs else args[0])
        return original(*args, **kwargs)

    offline_model.forward = spy
    try:
        h, w = 96, 128
        left = np.tile(np.linspace(0, 255, w, dtype=np.float32), (h, 1)).astype(np.uint8)
        left = np.dstack([left] * 3)
        right = np.full((h, w, 3), 200, np.uint8)
        result = CoTrackerStereoMatcher(offline_model).match(left, right, np.array([[40.0, 50.0]]))
    finally:
        del offline_model.forward
    (video,) = seen
    assert video.shape[:2] == (1, 2)
    frame0, frame1 = video[0, 0], video[0, 1]
    assert float(frame0.std()) > 50.0  # the gradient: the left image is frame 0 ...
    assert float(frame1.std()) < 1e-3  # ... and the flat right image is frame 1
    assert result.points_right_xy.shape == (1, 2) and result.score.shape == (1,)
    assert 0 <= result.points_right_xy[0, 0] <= w - 1  # back in the right image's pixels
    assert CoTrackerStereoMatcher.whole_frame  # the 3D tracker gives it whole frames, not crops


@pytest.mark.slow
def test_tracker3d_with_the_online_model_keeps_order_time_and_frames(online_model) -> None:
    world = StereoWorld(WorldConfig(phantom="tissue", seed=1, blur=False))
    geometry = StereoGeometry(world.calibration)
    pose = world.home_pose
    frames = []
    for k in range(10):
        p = pose.with_position(pose.position + np.array([0.3 * k, 0.0, 0.0]))
        left, right = world.render_static(p)
        t = 100.0 + k / 30.0
        frames.append(StereoFrame(left, right, FrameMeta(k, t, t)))
    tracker = Tracker3D(geometry, CoTrackerOnlineTracker(online_model), EpipolarMatcher())
    assert tracker.latency_frames == 15
    queries = grid_points(centre_template(frames[0].left.shape), 3)
    samples = [tracker.initialize(frames[0], queries)]
    for frame in frames[1:]:
        samples += tracker.update(frame)
    assert len(samples) == 1  # nothing is final before a window completes
    samples += tracker.flush()
    assert [s.frame_seq for s in samples] == list(range(10))
    assert [s.t_s for s in samples] == pytest.approx([f.meta.t_s for f in frames])
    first = np.asarray(samples[0].position_mm)
    truth = world.target_cam_mm(pose)
    assert np.all(np.isfinite(first)) and abs(first[2] - truth[2]) < 3.0  # camera frame, mm
    assert all(s.n_points == 9 for s in samples)
