"""What the loader refuses or leaves out rather than evaluate wrongly: several sessions'
calibrations, a folder without runs among folders with runs, robot samples without a position."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from lab.evaluation.loader import find_camera_to_robot, find_run_dirs
from lab.evaluation.run import RunData, RunMeta
from protocol.errors import ConfigError
from protocol.pose import Pose
from protocol.records import RobotSample, TrackSample


def _session(root: Path, calibration: str | None) -> Path:
    runs = root / "runs"
    (runs / "r1").mkdir(parents=True)
    (runs / "r1" / "manifest.json").write_text("{}")
    if calibration is not None:
        (root / "camera_to_robot.json").write_text(calibration)
    return runs


def test_sessions_beside_different_calibrations_are_refused(tmp_path: Path) -> None:
    a = _session(tmp_path / "a", '{"kind": "affine", "T": 1}')
    b = _session(tmp_path / "b", '{"kind": "affine", "T": 2}')
    with pytest.raises(ConfigError, match="different calibrations"):
        find_camera_to_robot([a, b])
    c = _session(tmp_path / "c", '{"kind": "affine", "T": 1}')  # the same file, copied
    assert find_camera_to_robot([a, c]) == tmp_path / "a" / "camera_to_robot.json"


def test_a_folder_without_runs_among_folders_with_runs_is_refused(tmp_path: Path) -> None:
    a = _session(tmp_path / "a", None)
    session = tmp_path / "b"
    _session(session, None)
    with pytest.raises(ConfigError, match=r"b: holds no run folder .*its runs are in .*b/runs"):
        find_run_dirs([a, session])
    assert find_run_dirs([a, session / "runs"]) == [a / "r1", session / "runs" / "r1"]
    assert find_run_dirs([tmp_path / "a" / "runs" / "r1"]) == [a / "r1"]


def test_robot_samples_without_a_finite_position_are_left_out(
    caplog: pytest.LogCaptureFixture,
) -> None:
    t = np.arange(0, 2, 1 / 250)
    robot = [
        RobotSample(float(ti), float(ti), Pose.from_position(np.array([ti, 0, 0]))) for ti in t
    ]
    robot[100] = RobotSample(float(t[100]), float(t[100]), Pose.from_position(np.full(3, np.nan)))
    tracks = [TrackSample(k, float(ti), (float(ti), 0.0, 0.0), 9, 9) for k, ti in enumerate(t[::8])]
    meta = RunMeta("r", "tissue", "xyz", 1.0, "r0", 9, "classical")
    with caplog.at_level(logging.WARNING):
        run = RunData.from_samples(meta, tracks, robot)
    assert len(run.truth_t_s) == len(t) - 1 and np.all(np.isfinite(run.truth_position_mm))
    assert "1 robot samples without a finite position left out" in caplog.text
