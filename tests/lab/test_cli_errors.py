"""Broken configs and plans stop the CLI before anything runs: exit 2, one line naming the field.
Every other failure is one line on stderr and a non-zero exit too, and output paths and backends
are checked before any long work or motion starts."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import lab.cli.evaluate as evaluate_cli
import lab.cli.experiment as experiment_cli
from lab.cli import error_line
from protocol.io import save_model
from protocol.plan import ExperimentPlan
from protocol.rig import RigConfig
from protocol.trajectory import TrajectorySpec


def _stereotap(*args: str) -> subprocess.CompletedProcess[str]:
    code = "import sys; from lab.cli import main; sys.argv = ['stereotap', *sys.argv[1:]]; main()"
    return subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120
    )


def test_broken_rig_config_names_the_field_and_writes_nothing(tmp_path: Path) -> None:
    rig = tmp_path / "rig.yaml"
    rig.write_text(yaml.safe_dump({"rig": "mock", "robot": {"rws_port": 0}}))
    plan = tmp_path / "plan.yaml"
    plan.write_text("{}\n")
    out = tmp_path / "out"
    result = _stereotap("run", "--rig", str(rig), "--plan", str(plan), "--out", str(out))
    assert result.returncode == 2
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("error: ") and "rig.yaml: robot.rws_port" in line
    assert not out.exists()


def test_plan_with_a_wrong_field_names_it(tmp_path: Path) -> None:
    rig = tmp_path / "rig.yaml"
    rig.write_text("rig: mock\n")
    plan = tmp_path / "plan.yaml"
    plan.write_text(yaml.safe_dump({"velocities_mm_s": [10, -5]}))
    result = _stereotap("run", "--rig", str(rig), "--plan", str(plan), "--out", str(tmp_path / "o"))
    assert result.returncode == 2
    assert "plan.yaml: velocities_mm_s: Value error, velocities must be positive" in result.stderr
    assert not (tmp_path / "o").exists()


def test_missing_calibration_is_a_clear_error(tmp_path: Path) -> None:
    rig = tmp_path / "rig.yaml"
    rig.write_text(f"rig: mock\ncamera_to_robot: {tmp_path / 'none.json'}\n")
    plan = tmp_path / "plan.yaml"
    plan.write_text("{}\n")
    result = _stereotap("run", "--rig", str(rig), "--plan", str(plan), "--out", str(tmp_path / "o"))
    assert result.returncode == 2
    assert "none.json: camera-to-robot calibration not found" in result.stderr
    assert not (tmp_path / "o" / "runs").exists()


def test_an_unforeseen_failure_is_still_one_line(monkeypatch, cli_error, tmp_path: Path) -> None:
    def boom(*_args, **_kw):
        raise RuntimeError("boom\nsecond line")

    monkeypatch.setattr(evaluate_cli, "load_and_evaluate", boom)
    (tmp_path / "camera_to_robot.json").write_text("{}")
    code, err = cli_error("evaluate", str(tmp_path), "--out", str(tmp_path / "o"),
                      "--calibration", str(tmp_path / "missing.json"))  # fmt: skip
    assert code == 2 and "missing.json" in err  # a missing file: bad input
    monkeypatch.setattr(evaluate_cli.CameraToRobot, "load", classmethod(lambda cls, p: None))
    code, err = cli_error("evaluate", str(tmp_path), "--out", str(tmp_path / "o"))
    assert (
        code == 1
        and err == "error: RuntimeError: boom; second line (rerun with --verbose for the traceback)"
    )


def test_bad_output_paths_and_backends_are_refused_before_the_rig_opens(
    monkeypatch, cli_error, tmp_path: Path
) -> None:
    def no_rig(*_args, **_kw):
        raise AssertionError("the rig must not be opened")

    monkeypatch.setattr(experiment_cli, "open_rig", no_rig)
    rig, plan = tmp_path / "rig.yaml", tmp_path / "plan.yaml"
    save_model(RigConfig(rig="mock"), rig)
    save_model(ExperimentPlan(), plan)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    code, err = cli_error("calibrate-stereo-robot", "--rig", str(rig),
                      "--out", str(blocker / "stereo.yaml"))  # fmt: skip
    assert code == 2 and "exists and is not a folder" in err
    views = tmp_path / "cal" / "stereo_views"
    views.mkdir(parents=True)
    (views / "left_pose000.png").write_bytes(b"")
    code, err = cli_error("calibrate-stereo-robot", "--rig", str(rig),
                      "--out", str(tmp_path / "cal" / "stereo.yaml"))  # fmt: skip
    assert code == 2 and "stereo_views holds 1 images of an earlier routine: --resume" in err
    code, err = cli_error("run", "--rig", str(rig), "--plan", str(plan),
                      "--out", str(tmp_path / "s"), "--backend", "foo")  # fmt: skip
    assert code == 2 and "unknown tracking backend 'foo'" in err
    (tmp_path / "s" / "runs" / "old-run").mkdir(parents=True)
    code, err = cli_error("run", "--rig", str(rig), "--plan", str(plan),
                      "--out", str(tmp_path / "s"))  # fmt: skip
    assert code == 2 and "already holds runs" in err
    # a calibration started afresh truncated the journal: a forgotten --resume lost its poses
    calib = tmp_path / "calib"
    calib.mkdir()
    (calib / "observations.jsonl").write_text('{"index": 0}\n{"index": 1}\n')
    code, err = cli_error("calibrate", "--rig", str(rig), "--out", str(calib))
    assert code == 2 and "holds 2 poses of an earlier routine: --resume" in err
    assert (calib / "observations.jsonl").read_text().count("\n") == 2


def test_validation_errors_are_flattened_to_one_line() -> None:
    with pytest.raises(ValueError) as info:
        TrajectorySpec(speed_mm_s=1000.0, duration_s=-1.0)
    line = error_line(info.value)
    assert "\n" not in line and "speed_mm_s" in line and "duration_s" in line
