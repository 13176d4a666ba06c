"""`stereotap sim-render` writes viewable pairs and a loadable calibration."""

from __future__ import annotations

from pathlib import Path

import cv2
from typer.testing import CliRunner

from lab.cli import app
from protocol.calibration import StereoCalibration


def test_sim_render_writes_pairs_and_calibration(tmp_path: Path) -> None:
    out = tmp_path / "sim"
    args = ["sim-render", "--phantom", "print3d", "--out", str(out), "--frames", "2", "--no-blur"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    for name in ("left_000.png", "right_000.png", "left_001.png", "right_001.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape == (1080, 1920, 3)
    assert StereoCalibration.load(out / "stereo.yaml").image_size == (1920, 1080)


def test_sim_render_rejects_unknown_phantom(tmp_path: Path) -> None:
    out = tmp_path / "sim"
    result = CliRunner().invoke(app, ["sim-render", "--phantom", "wood", "--out", str(out)])
    assert result.exit_code == 2  # a usage error, before anything renders
    assert "Invalid value for --phantom" in result.output
    assert not out.exists()
