"""Tracker3D at 80 mm/s on the simulated tissue phantom (blur and noise on): the image moves
about 45-50 px a frame and the random trajectory turns sharply, so a per-point prediction
overshoots; the query points are found as a group first."""

from __future__ import annotations

import numpy as np
import pytest
from tracking_scenes import Sequence, paper_error_mm, sequence

from protocol.plan import VirtualMask
from protocol.records import TrackSample
from tracking.classical import EpipolarMatcher, LKTracker
from tracking.geometry import StereoGeometry
from tracking.masking import mask_frame
from tracking.tracker3d import Tracker3D

PAPER_MM = 3.5  # the paper's 3D error at 80 mm/s


def _track(seq: Sequence, window_px: tuple[int, int] | None = None) -> list[TrackSample]:
    tracker = Tracker3D(StereoGeometry(seq.world.calibration), LKTracker(), EpipolarMatcher())
    samples = [tracker.initialize(mask_frame(seq.frames[0], window_px))]
    for frame in seq.frames[1:]:
        samples.extend(tracker.update(mask_frame(frame, window_px)))
    samples.extend(tracker.flush())
    assert [s.frame_seq for s in samples] == list(range(len(seq.frames)))
    steps_mm = np.linalg.norm(np.diff(seq.truth_cam_mm, axis=0), axis=1)
    assert np.median(steps_mm) > 0.8 * 80.0 / 30.0  # the scene really moved that fast
    return samples


def _error(seq: Sequence, samples: list[TrackSample]) -> float:
    tracked = np.array([s.position_mm for s in samples])
    return paper_error_mm(tracked, seq.truth_cam_mm, seq.axes)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 4])
def test_fast_xyz_motion_is_tracked_well_under_the_papers_error(seed: int) -> None:
    seq = sequence("xyz", 80.0, 4.0, seed=seed)
    samples = _track(seq)
    assert all(s.valid for s in samples)
    err = _error(seq, samples)
    print(f"\nxyz at 80 mm/s, seed {seed}: mean 3D error {err:.3f} mm")
    assert err < PAPER_MM / 7  # 0.5 mm; zero-motion LK starts gave 0.9 and 1.3 mm here


@pytest.mark.slow
@pytest.mark.parametrize(("stage", "seed"), [("xy", 2), ("xyz", 7)])
def test_fast_motion_behind_the_virtual_mask_keeps_the_target(stage: str, seed: int) -> None:
    """The protocol's mask hides the target's surroundings, and these trajectories take part of
    the template under it at sharp turns: per-point prediction and re-anchoring locked onto
    wrong places there (5.0 and 9.4 mm, with frames of no position at all)."""
    seq = sequence(stage, 80.0, 4.0, seed=seed)
    samples = _track(seq, VirtualMask().window_px)
    assert all(s.valid for s in samples)
    err = _error(seq, samples)
    print(f"\n{stage} at 80 mm/s behind the mask, seed {seed}: mean 3D error {err:.3f} mm")
    assert err < PAPER_MM / 7
