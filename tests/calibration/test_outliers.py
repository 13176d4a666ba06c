"""A gross error in one pose (a frame taken in motion) is screened out before the fit."""

from __future__ import annotations

import numpy as np

from lab.calibration.routine import PoseObservation, fit_observations
from protocol.pose import Pose, rotvec_to_matrix
from protocol.poses import PoseSetSpec, make_pose_set


def test_one_gross_outlier_is_left_out_and_listed() -> None:
    rng = np.random.default_rng(3)
    poses = make_pose_set(PoseSetSpec(counts=(4, 4, 3)))
    R = rotvec_to_matrix(np.array([0.3, -2.5, 0.4]))
    t = np.array([400.0, -20.0, 310.0])
    observations = []
    for i, p in enumerate(poses.positions_mm):
        cam = R.T @ (p - t) + rng.normal(0, 0.02, 3)
        if i == 7:
            cam = cam + np.array([1.5, -6.0, 9.0])  # the board seen mid-move
        pose = Pose.from_position(p)
        observations.append(PoseObservation(i, pose, pose, cam, 20))
    result = fit_observations(observations, poses.held_out)
    rejected = [o for o in result.observations if not o.ok]
    assert [o.index for o in rejected] == [7] and rejected[0].reason.startswith("outlier")
    assert result.affine.held_out is not None and result.affine.held_out.mean_mm < 0.1
