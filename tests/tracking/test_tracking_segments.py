"""Segment-plane answers for points without a consistent disparity: the robust plane fit, the
row's background fill, and the matcher's segments mode (and its command-line flag) on pairs of
known geometry."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest
from tracking_scenes import occluded_square, shifted, texture
from typer.testing import CliRunner

from lab.cli import app
from tracking.classical import EpipolarMatcher
from tracking.classical.segments import fit_plane, row_background_fill, segment_fill


def test_plane_fit_ignores_a_third_of_gross_outliers() -> None:
    rng = np.random.default_rng(1)
    xs, ys = rng.uniform(0, 100, 300), rng.uniform(0, 80, 300)
    d = 0.05 * xs - 0.1 * ys + 20.0 + rng.normal(0, 0.1, 300)
    d[:100] = rng.uniform(0, 60, 100)
    coef, support = fit_plane(xs, ys, d, 1.0, np.random.default_rng(0))
    assert np.allclose(coef, [0.05, -0.1, 20.0], atol=0.02)
    assert 195 <= support <= 215
    assert fit_plane(xs[:2], ys[:2], d[:2], 1.0, np.random.default_rng(0))[1] == 0


def test_row_fill_takes_the_background_side() -> None:
    disparity = np.tile(np.r_[np.full(10, 5.0), np.full(10, 30.0)], (3, 1))
    consistent = np.ones_like(disparity, bool)
    consistent[:, 7:12] = False  # a gap across the depth edge
    consistent[2] = False  # a row with no consistent pixel
    out = row_background_fill(disparity, consistent, np.array([8, 11, 5]), np.array([0, 1, 2]))
    assert out[:2].tolist() == [5.0, 5.0] and np.isnan(out[2])


def test_segment_fill_extrapolates_the_plane_and_falls_back_to_the_row() -> None:
    ys, xs = np.mgrid[:40, :60]
    disparity = 10.0 + 0.2 * xs
    labels = (xs >= 30).astype(np.int64)
    consistent = np.ones_like(disparity, bool)
    consistent[:, 20:30] = False  # the part of segment 0 the right camera misses
    consistent[:, 30:] = False  # segment 1 has no support at all
    disparity[~consistent] = 50.0  # whatever the matcher made of them
    px, py = np.array([25, 45]), np.array([10, 20])
    out = segment_fill(disparity, consistent, labels, px, py, 1.0, 0.1)
    assert out[0] == pytest.approx(15.0, abs=1e-6)  # the plane of the visible part
    assert out[1] == pytest.approx(10.0 + 0.2 * 19)  # the nearest consistent pixel on the row


@pytest.mark.parametrize("method", ["sgm", "filter", "sgm+filter"])
def test_segments_mode_answers_hidden_points_with_the_background(method: str) -> None:
    pytest.importorskip("skimage.segmentation")
    # a brighter square in front: its edge is a colour edge
    left, right = occluded_square(back_levels=(0.0, 110.0), front_levels=(145.0, 255.0))
    pts = np.array([[140.0, 60.0], [100.0, 60.0], [200.0, 60.0], [10.0, 60.0]])
    m = EpipolarMatcher(
        patch_radius=3, max_disparity_px=60, lr_tolerance_px=0.5, segments=True, method=method
    )
    res = m.match(left, right, pts)
    assert res.valid.tolist() == [False, True, True, False]  # hidden; x=10: match off the image
    d = pts[:, 0] - res.points_right_xy[:, 0]
    assert np.allclose(d, [20.0, 20.0, 40.0, 20.0], atol=0.3)
    lo, hi = np.full(4, 0.0), np.full(4, 15.0)
    capped = m.match_in_range(left, right, pts, lo, hi)
    assert not capped.valid.any() and np.all(pts[:, 0] - capped.points_right_xy[:, 0] <= 15.0)
    with pytest.raises(ValueError, match="finite max_disparity_px"):
        EpipolarMatcher(segments=True).match(left, right, pts)


def test_stereo_match_cli_segments_mode(tmp_path: Path) -> None:
    pytest.importorskip("skimage.segmentation")
    left = texture((120, 240), seed=13)
    cv2.imwrite(str(tmp_path / "l.png"), left)
    cv2.imwrite(str(tmp_path / "r.png"), shifted(left, -17.0, 0.0))
    (tmp_path / "in.csv").write_text("x,y\n120,50\n200,80\n")
    args = ["stereo-match", str(tmp_path / "l.png"), str(tmp_path / "r.png")]
    args += ["--points", str(tmp_path / "in.csv"), "--out", str(tmp_path / "out.csv")]
    res = CliRunner().invoke(app, [*args, "--segments", "--max-disparity", "40"])
    assert res.exit_code == 0, res.output
    with (tmp_path / "out.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [abs(float(r["x"]) - float(r["x_right"]) - 17.0) < 0.3 for r in rows] == [True] * 2
    res = CliRunner().invoke(app, [*args, "--segments"])
    assert res.exit_code == 2 and "--segments needs --max-disparity" in res.output
    res = CliRunner().invoke(app, [*args, "--segments", "--max-disparity", "40", "--method", "x"])
    assert res.exit_code == 2 and "method must be one of" in res.output
    res = CliRunner().invoke(app, [*args, "--method", "filter"])
    assert res.exit_code == 2 and "with --segments only" in res.output


def test_stereo_match_cli_filter_method(tmp_path: Path) -> None:
    pytest.importorskip("skimage.segmentation")
    left = cv2.cvtColor(texture((120, 240), seed=14), cv2.COLOR_GRAY2BGR)
    cv2.imwrite(str(tmp_path / "l.png"), left)
    cv2.imwrite(str(tmp_path / "r.png"), shifted(left, -23.0, 0.0))
    (tmp_path / "in.csv").write_text("x,y\n120,50\n200,80\n")
    args = ["stereo-match", str(tmp_path / "l.png"), str(tmp_path / "r.png")]
    args += ["--points", str(tmp_path / "in.csv"), "--out", str(tmp_path / "out.csv")]
    res = CliRunner().invoke(
        app, [*args, "--segments", "--max-disparity", "40", "--method", "sgm+filter"]
    )
    assert res.exit_code == 0, res.output
    with (tmp_path / "out.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [abs(float(r["x"]) - float(r["x_right"]) - 23.0) < 0.3 for r in rows] == [True] * 2


def test_segments_mode_refuses_a_problem_too_big_for_its_memory_limit() -> None:
    img = texture((200, 320), seed=3)
    m = EpipolarMatcher(segments=True, max_disparity_px=64, dense_memory_limit_gb=0.01)
    pts = np.array([[100.0, 20.0], [200.0, 180.0]])  # 200 rows x 320 px x 65 disparities
    with pytest.raises(ValueError, match=r"about 0\.1 GB for 200 rows x 320 px x 65 disparities"):
        m.match(img, shifted(img, -10.0, 0.0), pts)
    roomy = EpipolarMatcher(segments=True, max_disparity_px=64, dense_memory_limit_gb=0.2)
    assert roomy.match(img, shifted(img, -10.0, 0.0), pts).valid.any()
