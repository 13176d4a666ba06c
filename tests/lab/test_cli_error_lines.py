"""Error lines name the file at fault: points outside the image name their CSV file, a pair of
two sizes names both images, and a file with several problems lists them apart ("; ")."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml

from mocks.world.scope import paper_scope_calibration
from protocol.io import save_model
from protocol.rig import RigConfig


def test_points_outside_the_image_name_their_csv_file(cli_error, tmp_path: Path) -> None:
    left, right = tmp_path / "l.png", tmp_path / "r.png"
    cv2.imwrite(str(left), np.zeros((32, 48, 3), np.uint8))
    cv2.imwrite(str(right), np.zeros((32, 48, 3), np.uint8))
    points = tmp_path / "points.csv"
    points.write_text("x,y\n10,10\n100,10\n")
    out = tmp_path / "o" / "m.csv"
    code, err = cli_error("stereo-match", str(left), str(right), "--points", str(points),
                          "--out", str(out))  # fmt: skip
    assert code == 2 and err == (
        f"error: {points}: points: 1 point(s) outside the 48x32 image, first #1 at (100.0, 10.0)"
    )
    seq = tmp_path / "seq"
    seq.mkdir()
    w, h = paper_scope_calibration().image_size
    for side in ("left", "right"):
        cv2.imwrite(str(seq / f"{side}_0.png"), np.zeros((h, w, 3), np.uint8))
    calib = tmp_path / "stereo.yaml"
    paper_scope_calibration().save(calib)
    points.write_text(f"x,y\n{w + 5},10\n")
    code, err = cli_error("track", str(seq), "--calib", str(calib), "--points", str(points),
                          "--out", str(out))  # fmt: skip
    assert code == 2 and err.startswith(f"error: {points}: points: 1 point(s) outside the ")
    assert not out.parent.exists()


def test_a_pair_of_two_sizes_names_both_images(cli_error, tmp_path: Path) -> None:
    left, right = tmp_path / "l.png", tmp_path / "r.png"
    cv2.imwrite(str(left), np.zeros((32, 48, 3), np.uint8))
    cv2.imwrite(str(right), np.zeros((30, 40, 3), np.uint8))
    points = tmp_path / "points.csv"
    points.write_text("x,y\n10,10\n")
    code, err = cli_error("stereo-match", str(left), str(right), "--points", str(points),
                          "--out", str(tmp_path / "m.csv"))  # fmt: skip
    assert code == 2 and err == (
        f"error: {left} is 48x32 but {right} is 40x30: a rectified pair has one size"
    )


def test_several_problems_of_a_file_are_listed_apart(cli_error, tmp_path: Path) -> None:
    rig, plan = tmp_path / "rig.yaml", tmp_path / "plan2.yaml"
    save_model(RigConfig(rig="mock"), rig)
    plan.write_text(yaml.safe_dump({"velocities_mm_s": ["fast"], "foo": 1}))
    code, err = cli_error("run", "--rig", str(rig), "--plan", str(plan),
                          "--out", str(tmp_path / "s"))  # fmt: skip
    assert code == 2
    first, second = err.removeprefix("error: ").split("; ")
    assert first.startswith(f"{plan}: velocities_mm_s.0: Input should be a valid number")
    assert second == f"{plan}: foo: Extra inputs are not permitted"
