"""Relative file paths in a rig file are taken from the rig file's folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from protocol.rig import load_rig


def test_relative_paths_resolve_from_the_rig_files_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig_dir = tmp_path / "rigs"
    rig_dir.mkdir()
    (rig_dir / "lab.yaml").write_text(
        "rig: abb\n"
        "robot: {credentials: {password_file: secrets/rws}}\n"
        "tracking: {online_weights: w/online.pth, offline_weights: /opt/w/offline.pth}\n"
        "stereo_calibration: calib/stereo.yaml\n"
        "camera_to_robot: calib/camera_to_robot.json\n"
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    config = load_rig(Path("../rigs/lab.yaml"))
    base = (elsewhere / "../rigs").absolute()
    assert config.stereo_calibration == base / "calib/stereo.yaml"
    assert config.camera_to_robot == base / "calib/camera_to_robot.json"
    assert config.tracking.online_weights == base / "w/online.pth"
    assert config.tracking.offline_weights == Path("/opt/w/offline.pth")
    assert config.robot.credentials.password_file == base / "secrets/rws"
    assert config.cameras.left_device == "/dev/video0"  # device names are not files to resolve


def test_home_folder_and_unset_paths_are_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    path = tmp_path / "rig.yaml"
    path.write_text("rig: mock\nstereo_calibration: ~/calib/stereo.yaml\n")
    config = load_rig(path)
    assert config.stereo_calibration == tmp_path / "home/calib/stereo.yaml"
    assert config.camera_to_robot is None
    assert config.tracking.online_weights is None
