"""Robot-driven stereo calibration: board tilts that pivot about its centre, and the whole routine
on the mock rig recovering the simulated scope's calibration."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lab.calibration.auto_stereo import tilted_poses
from lab.rig import OperatorMount, Rig
from lab.session import calibrate_stereo_rig
from protocol.calibration import StereoCalibration
from protocol.errors import ConfigError
from protocol.pose import Pose, matrix_to_rotvec
from protocol.rig import RigConfig, SafetyLimits

START = Pose((400.0, 0.0, 300.0), (0.0, 0.0, 1.0, 0.0))  # tool pointing down
PIVOT = (10.0, 0.0, 120.0)  # board centre in the flange frame


def _board_centre(pose: Pose) -> np.ndarray:
    return (pose.matrix() @ np.append(PIVOT, 1.0))[:3]


def test_tilts_pivot_about_the_board_centre() -> None:
    spread = (6.0, 6.0, 6.0)
    poses = tilted_poses(START, 12, SafetyLimits(), PIVOT, spread_mm=spread, seed=3)
    centre0 = _board_centre(START)
    angles = []
    for pose in poses:
        # the board centre only moves by the deliberate shift, not by the tilt's lever arm
        assert np.all(np.abs(_board_centre(pose) - centre0) <= np.asarray(spread) / 2 + 1e-9)
        rel = pose.rotation() @ START.rotation().T
        angles.append(np.linalg.norm(matrix_to_rotvec(rel)))
        assert SafetyLimits().contains(pose.position, 5.0)
    assert min(angles) > 0.1 and max(angles) < 0.6  # really tilted, within the set limits
    # without the pivot the same tilts swing the board tens of mm (out of the scope's view)
    flange = tilted_poses(START, 12, SafetyLimits(), spread_mm=spread, seed=3)
    swing = [np.linalg.norm(_board_centre(p) - centre0) for p in flange]
    assert max(swing) > 30.0


def test_missing_board_centre_is_a_clear_error(tmp_path: Path) -> None:
    rig = Rig(RigConfig(), None, None, None, OperatorMount(lambda _m: True), START, "abb")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"board\.centre_tool_mm"):
        calibrate_stereo_rig(rig, tmp_path / "stereo.yaml")


@pytest.mark.slow
def test_robot_driven_calibration_recovers_the_mock_scope(tmp_path: Path) -> None:
    from lab.rig import open_rig

    out = tmp_path / "stereo.yaml"
    seen: list[int] = []
    with open_rig(RigConfig(rig="mock")) as rig:
        result = calibrate_stereo_rig(
            rig, out, views=8, settle_s=0.2, progress=lambda d, n, _l: seen.append(d)
        )
        truth = rig.stereo
        back_home = rig.robot.current_pose().pose.position - np.asarray(rig.home.position_mm)
    assert seen == list(range(1, 9))
    assert np.linalg.norm(back_home) < 0.5  # the routine returns the robot where it started
    assert result.n_used >= 7
    cal = StereoCalibration.load(out)
    assert out.with_name("stereo_summary.md").is_file()
    got, want = cal.arrays(), truth.arrays()
    for K, K_true in ((got["K1"], want["K1"]), (got["K2"], want["K2"])):
        assert np.allclose(np.diag(K)[:2], np.diag(K_true)[:2], rtol=0.005)  # focal within 0.5 %
        assert np.allclose(K[:2, 2], K_true[:2, 2], atol=8.0)  # principal point within 8 px
    assert cal.baseline_mm == pytest.approx(truth.baseline_mm, rel=0.005)
    assert cal.rms_px < 0.1
