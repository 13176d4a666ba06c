"""A CoTracker3 backend without its weights is refused before the rig opens or any output is
made: `run`, `replay` and `demo` leave --out as it was, and a rerun with a working backend is
not refused for what the failed one left. Exit 1 (a model that fails), one line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import lab.cli.experiment as experiment_cli
import lab.demo as demo
from protocol.calibration import CameraToRobot
from protocol.io import save_model
from protocol.plan import ExperimentPlan
from protocol.rig import RigConfig


def _never(*_args, **_kw):
    raise AssertionError("must not be reached: the backend was refused too late")


@pytest.fixture(autouse=True)
def no_weights(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    empty = tmp_path / "weights"
    empty.mkdir()
    monkeypatch.setenv("STEREOTAP_WEIGHTS_DIR", str(empty))
    monkeypatch.setattr(experiment_cli, "open_rig", _never)
    monkeypatch.setattr(demo, "open_rig", _never)
    return empty


def _assert_missing_weights(code: int, err: str, weights: Path) -> None:
    assert code == 1, err
    assert err.startswith("error: backend cotracker3: the online CoTracker3 weights not found: ")
    assert str(weights / "scaled_online.pth") in err and "stereotap weights download" in err


def test_run_refuses_missing_weights_before_the_rig_opens(
    cli_error, tmp_path: Path, no_weights: Path
) -> None:
    c2r = tmp_path / "camera_to_robot.json"
    CameraToRobot(kind="rigid", T_robot_cam=np.hstack([np.eye(3), np.zeros((3, 1))])).save(c2r)
    rig, plan = tmp_path / "rig.yaml", tmp_path / "plan.yaml"
    save_model(RigConfig(rig="mock", camera_to_robot=c2r), rig)
    save_model(ExperimentPlan(), plan)
    out = tmp_path / "session"
    code, err = cli_error("run", "--rig", str(rig), "--plan", str(plan), "--out", str(out),
                          "--backend", "cotracker3")  # fmt: skip
    _assert_missing_weights(code, err, no_weights)
    assert not out.exists()


def test_replay_refuses_missing_weights_before_out_is_made(
    cli_error, tmp_path: Path, no_weights: Path
) -> None:
    runs = tmp_path / "runs"
    runs.mkdir()
    out = tmp_path / "retracked"
    code, err = cli_error("replay", str(runs), "--out", str(out), "--backend", "cotracker3")
    _assert_missing_weights(code, err, no_weights)
    assert not out.exists()


def test_demo_refuses_missing_weights_before_writing_its_templates(
    cli_error, tmp_path: Path, no_weights: Path
) -> None:
    out = tmp_path / "demo-out"
    code, err = cli_error("demo", "--out", str(out), "--backend", "cotracker3")
    _assert_missing_weights(code, err, no_weights)
    assert not out.exists()
    with pytest.raises(Exception, match="weights not found"):
        demo.run_demo(out, backend="cotracker3")  # the library call checks it too
    assert not out.exists()


def test_weights_a_rig_file_names_are_the_ones_looked_for(
    cli_error, tmp_path: Path, no_weights: Path
) -> None:
    (no_weights / "scaled_online.pth").write_bytes(b"")
    (no_weights / "scaled_offline.pth").write_bytes(b"")
    rig, plan = tmp_path / "rig.yaml", tmp_path / "plan.yaml"
    rig.write_text("rig: mock\ntracking: {offline_weights: w/offline.pth}\n")
    save_model(ExperimentPlan(), plan)
    code, err = cli_error("run", "--rig", str(rig), "--plan", str(plan),
                          "--out", str(tmp_path / "s"), "--backend", "cotracker3")  # fmt: skip
    assert (
        code == 1
        and f"offline CoTracker3 weights not found: {tmp_path / 'w' / 'offline.pth'}" in err
    )
