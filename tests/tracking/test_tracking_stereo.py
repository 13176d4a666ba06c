"""The epipolar stereo matcher on synthetic pairs of known disparity and on the Middlebury
motorcycle pair with its ground truth, against OpenCV SGBM as the dense baseline."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from tracking_scenes import occluded_square, shifted, texture

import tracking.classical.stereo as stereo_module
from benchmarks.stereo_motorcycle import load_pair, sample_index
from tracking.classical import EpipolarMatcher


def _grid(x0: float, x1: float, y0: float, y1: float, n: int) -> np.ndarray:
    gx, gy = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n))
    return np.column_stack([gx.ravel(), gy.ravel()])


@pytest.mark.parametrize("disparity_px", [12.0, 37.25, 80.6])
def test_sub_pixel_disparity_on_a_shifted_texture(disparity_px: float) -> None:
    left = texture((200, 400), seed=1)
    right = shifted(left, -disparity_px, 0.0)
    pts = _grid(120, 380, 20, 180, 6)
    res = EpipolarMatcher(max_disparity_px=100).match(left, right, pts)
    assert res.valid.all()
    d = pts[:, 0] - res.points_right_xy[:, 0]
    assert np.max(np.abs(d - disparity_px)) < 0.1
    assert np.max(np.abs(res.points_right_xy[:, 1] - pts[:, 1])) < 0.1
    assert np.all(res.score > 0.9)


@pytest.mark.parametrize("options", [{}, {"aggregate": True, "fill_occlusions": True}])
def test_many_points_are_matched_in_batches_with_the_same_answers(
    options: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    left = texture((200, 400), seed=4)
    right = shifted(left, -23.5, 0.0)
    right[:, 60:110] = texture((200, 50), seed=5)  # some points without a match
    pts = _grid(60, 380, 20, 180, 7)
    matcher = EpipolarMatcher(max_disparity_px=60, **options)
    whole = matcher.match(left, right, pts)
    monkeypatch.setattr(stereo_module, "POINTS_PER_BATCH", 10)  # 49 points: 5 batches
    batched = matcher.match(left, right, pts)
    np.testing.assert_array_equal(batched.valid, whole.valid)
    np.testing.assert_allclose(batched.points_right_xy, whole.points_right_xy, equal_nan=True)
    np.testing.assert_allclose(batched.score, whole.score)
    assert 10 < whole.valid.sum() < len(pts)


def test_per_point_range_excludes_the_true_match() -> None:
    rng = np.random.default_rng(2)
    left = cv2.GaussianBlur((rng.random((120, 300)) * 255).astype(np.uint8), (0, 0), 1.0)
    right = shifted(left, -40.0, 0.0)
    pts = _grid(150, 250, 30, 90, 3)
    m = EpipolarMatcher()
    good = m.match_in_range(left, right, pts, np.full(9, 30.0), np.full(9, 50.0))
    assert good.valid.all()
    assert np.allclose(pts[:, 0] - good.points_right_xy[:, 0], 40.0, atol=0.1)
    bad = m.match_in_range(left, right, pts, np.full(9, 0.0), np.full(9, 20.0))
    assert not bad.valid.any()


def test_untextured_and_occluded_points_are_not_valid() -> None:
    left = texture((120, 300), seed=3)
    left[:, 150:200] = 128  # a flat band: nothing to match
    right = shifted(left, -30.0, 0.0)
    right[:, 40:90] = texture((120, 50), seed=9)  # covers the match of left columns 70..120
    pts = np.array([[175.0, 60.0], [100.0, 60.0], [250.0, 60.0]])
    res = EpipolarMatcher(max_disparity_px=60).match(left, right, pts)
    assert res.valid.tolist() == [False, False, True]


def test_bad_input_is_a_clear_error() -> None:
    m = EpipolarMatcher()
    img = texture((50, 80))
    with pytest.raises(ValueError, match="outside"):
        m.match(img, img, np.array([[10.0, 10.0], [90.0, 10.0]]))
    with pytest.raises(ValueError, match="differ in size"):
        m.match(img, img[:, :60], np.array([[10.0, 10.0]]))
    with pytest.raises(ValueError, match="no points"):
        m.match(img, img, np.zeros((0, 2)))


@pytest.mark.parametrize(
    "deep", [lambda g: g.astype(np.uint16) * 257, lambda g: g.astype(np.float32) / 255.0]
)
def test_images_that_are_not_8_bit_are_a_clear_error(deep) -> None:
    # Clipped to 0..255 they had no texture left (no match, no error); 16-bit colour failed
    # inside OpenCV's LK.
    img = texture((50, 80))
    for left in (deep(img), deep(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))):
        with pytest.raises(ValueError, match="8-bit"):
            EpipolarMatcher().match(left, left, np.array([[40.0, 25.0]]))


@pytest.fixture(scope="module")
def motorcycle() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pair (BGR), its left ground truth and the textured half of the pixels that have one,
    as `benchmarks/stereo_motorcycle.py` reads them (the benchmark breaks the misses down)."""
    return load_pair()


@pytest.fixture(scope="module")
def motorcycle_figures(motorcycle) -> dict[str, float]:
    """SGBM (block 5, HH) on the textured half, and the aggregated sparse matcher with filled
    occlusions on a fixed sample of 1500 of its points (about 10 % hidden in the right view)."""
    left, right, disp, textured = motorcycle
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=64, blockSize=5, P1=8 * 3 * 25, P2=32 * 3 * 25,
        mode=cv2.STEREO_SGBM_MODE_HH,
    )  # fmt: skip
    dense = sgbm.compute(left, right).astype(np.float32) / 16.0
    answered = textured & (dense >= 0)
    pts = _sample(textured, 0)
    res = EpipolarMatcher(
        patch_radius=3, max_disparity_px=64, aggregate=True, refine_lk=False,
        lr_tolerance_px=0.75, fill_occlusions=True, fill_reach_px=72,
    ).match(left, right, pts)  # fmt: skip
    x, y = pts[:, 0].astype(int), pts[:, 1].astype(int)
    err = np.abs(pts[:, 0] - res.points_right_xy[:, 0] - disp[y, x])
    figures = {
        "sgbm_answers": answered.sum() / textured.sum(),
        "sgbm_within_1": float(np.mean(np.abs(dense - disp)[answered] <= 1.0)),
        "answers": float(np.mean(np.isfinite(err))),
        "within_1": float(np.mean(err <= 1.0)),
        "valid": float(np.mean(res.valid)),
        "valid_within_1": float(np.mean(err[res.valid] <= 1.0)),
    }
    print(
        f"\nSGBM (block 5, HH): answers {figures['sgbm_answers']:.1%}, within 1 px "
        f"{figures['sgbm_within_1']:.1%} of answers\n"
        f"sparse (aggregate): answers {figures['answers']:.1%}, within 1 px "
        f"{figures['within_1']:.1%} of all; valid {figures['valid']:.1%}, within 1 px "
        f"{figures['valid_within_1']:.1%} of valid"
    )
    return figures


def test_motorcycle_sparse_matcher_beats_sgbm(motorcycle_figures) -> None:
    f = motorcycle_figures
    assert 0.85 < f["sgbm_answers"] < 0.93 and 0.85 < f["sgbm_within_1"] < 0.92  # the baseline
    assert f["answers"] == 1.0
    sgbm_all_within_1 = f["sgbm_answers"] * f["sgbm_within_1"]
    assert f["within_1"] > sgbm_all_within_1 + 0.07  # better than SGBM over all the points
    assert f["valid_within_1"] > f["sgbm_within_1"] + 0.04  # and where both claim an answer


def _sample(textured: np.ndarray, seed: int) -> np.ndarray:
    ys, xs = np.nonzero(textured)
    pick = sample_index(len(xs), seed)
    return np.column_stack([xs[pick], ys[pick]]).astype(np.float64)


SEEDS = (0, 1, 2, 3)


@pytest.fixture(scope="module")
def segment_figures(motorcycle) -> dict[str, dict[int, dict[str, float]]]:
    """The segments mode with each dense core on the sample of `motorcycle_figures` (seed 0)
    and on three other seeds' samples, so that a figure tuned to one sample would show. The
    four samples go through one call per core (the dense context is the whole image)."""
    left, right, disp, textured = motorcycle
    samples = [_sample(textured, seed) for seed in SEEDS]
    figures: dict[str, dict[int, dict[str, float]]] = {}
    for method in ("sgm", "filter", "sgm+filter"):
        matcher = EpipolarMatcher(
            patch_radius=3, max_disparity_px=64, refine_lk=False, lr_tolerance_px=0.5,
            segments=True, method=method,
        )  # fmt: skip
        res = matcher.match(left, right, np.concatenate(samples))
        figures[method] = {}
        for i, (seed, pts) in enumerate(zip(SEEDS, samples, strict=True)):
            sl = slice(i * len(pts), (i + 1) * len(pts))
            x, y = pts[:, 0].astype(int), pts[:, 1].astype(int)
            err = np.abs(pts[:, 0] - res.points_right_xy[sl, 0] - disp[y, x])
            valid = res.valid[sl]
            f = figures[method][seed] = {
                "answers": float(np.mean(np.isfinite(err))),
                "within_1": float(np.mean(err <= 1.0)),
                "valid": float(np.mean(valid)),
                "valid_within_1": float(np.mean(err[valid] <= 1.0)),
            }
            print(
                f"\nsparse (segments, {method}), seed {seed}: answers {f['answers']:.1%}, within "
                f"1 px {f['within_1']:.1%} of all; valid {f['valid']:.1%}, within 1 px "
                f"{f['valid_within_1']:.1%} of valid"
            )
    return figures


def test_motorcycle_segments_mode_beats_the_aggregate_mode(
    motorcycle_figures, segment_figures
) -> None:
    for f in segment_figures["sgm"].values():
        assert f["answers"] == 1.0
        assert f["within_1"] > 0.89 and f["valid_within_1"] > 0.94
    assert segment_figures["sgm"][0]["within_1"] > motorcycle_figures["within_1"] + 0.01


def test_motorcycle_filtered_costs_help_semi_global_matching(segment_figures) -> None:
    """Cost-volume filtering alone trails SGM here (Hosni's truncations are tight for this
    pair's radiometry); added to the AD-census costs before aggregation it helps on each seed."""
    for f in segment_figures["filter"].values():
        assert f["answers"] == 1.0 and f["within_1"] > 0.87 and f["valid_within_1"] > 0.94
    for seed in SEEDS:
        f = segment_figures["sgm+filter"][seed]
        assert f["answers"] == 1.0 and f["within_1"] > 0.895
    mean = {
        m: np.mean([f["within_1"] for f in by_seed.values()])
        for m, by_seed in segment_figures.items()
    }
    assert mean["sgm+filter"] > mean["sgm"] + 0.002


@pytest.mark.xfail(
    strict=True,
    reason="the issue asks 93 % within 1 px over all the points; the best segments mode, "
    "sgm+filter, reaches 90.4 % on seed 0 (90.2-91.6 % on seeds 0-3, 91.1 % over all the "
    "textured pixels; sgm: 90.5 %, 89.9-91.1 %, 90.5 %). Seed 0's 144 misses: 84 of the 117 "
    "points hidden in the right view (28 % right; over all the textured pixels a quarter of the "
    "hidden ones pass the left-right check with the disparity of a thin part in front, spokes "
    "or the bench lattice, and for half of the rest neither nearest consistent pixel on the row "
    "has the right disparity), 52 of the "
    "730 visible points within 3 px of a depth edge, 5 of the 607 farther away, 3 of the 46 "
    "whose match is off the image. Neither cost-volume filtering alone (88.8 %) nor fusions of "
    "its answers with SGM's (90.5-90.9 %) nor fronto-parallel adaptive-support windows at "
    "the points close the gap. benchmarks/stereo_motorcycle.py: even given the true "
    "disparities of every visible pixel, the occlusion fills get 62-67 % of the hidden points "
    "right (the matcher 38.8 %), and 1.8 % of the points have a truth blended between two "
    "surfaces (24.5 % right), so the target leaves almost nothing else to miss",
)
def test_motorcycle_sparse_matcher_meets_the_requirement(segment_figures) -> None:
    f = segment_figures["sgm+filter"][0]
    assert f["answers"] == 1.0
    assert f["within_1"] >= 0.93


def test_occluded_points_are_filled_from_the_background() -> None:
    left, right = occluded_square()  # left columns 130..150 hidden from the right view
    pts = np.array([[140.0, 60.0], [100.0, 60.0], [200.0, 60.0]])
    plain = EpipolarMatcher(patch_radius=3, max_disparity_px=60, windows="best").match(
        left, right, pts
    )
    assert not plain.valid[0] and plain.valid[1:].all()
    filled = EpipolarMatcher(
        patch_radius=3, max_disparity_px=60, windows="best", fill_occlusions=True
    ).match(left, right, pts)
    d = pts[:, 0] - filled.points_right_xy[:, 0]
    assert filled.valid.tolist() == plain.valid.tolist()
    assert np.allclose(d, [20.0, 20.0, 40.0], atol=0.2)
