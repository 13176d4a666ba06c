"""Tracker3D at 80 mm/s on the simulated tissue phantom (blur and noise on): the image moves
about 45-50 px a frame, so each point's LK search must start from its predicted position."""

from __future__ import annotations

import numpy as np
import pytest
from tracking_scenes import paper_error_mm, sequence

from tracking.classical import EpipolarMatcher, LKTracker
from tracking.geometry import StereoGeometry
from tracking.tracker3d import Tracker3D

PAPER_MM = 3.5  # the paper's 3D error at 80 mm/s


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 4])
def test_fast_xyz_motion_is_tracked_well_under_the_papers_error(seed: int) -> None:
    seq = sequence("xyz", 80.0, 4.0, seed=seed)
    tracker = Tracker3D(StereoGeometry(seq.world.calibration), LKTracker(), EpipolarMatcher())
    samples = [tracker.initialize(seq.frames[0])]
    for frame in seq.frames[1:]:
        samples.extend(tracker.update(frame))
    samples.extend(tracker.flush())
    assert [s.frame_seq for s in samples] == list(range(len(seq.frames)))
    assert all(s.valid for s in samples)
    steps_mm = np.linalg.norm(np.diff(seq.truth_cam_mm, axis=0), axis=1)
    assert np.median(steps_mm) > 0.8 * 80.0 / 30.0  # the scene really moved that fast
    tracked = np.array([s.position_mm for s in samples])
    err = paper_error_mm(tracked, seq.truth_cam_mm, seq.world.truth.T_robot_cam, seq.axes)
    print(f"\nxyz at 80 mm/s, seed {seed}: mean 3D error {err:.3f} mm")
    assert err < PAPER_MM / 7  # 0.5 mm; zero-motion LK starts gave 0.9 and 1.3 mm here
