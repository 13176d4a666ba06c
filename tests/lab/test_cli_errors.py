"""Broken configs and plans stop the CLI before anything runs: exit 2, one line naming the field."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml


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
