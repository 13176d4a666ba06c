"""Semi-global matching at sparse points: census codes, ray costs and their aggregation, and the
matcher's aggregate mode on pairs of known disparity."""

from __future__ import annotations

import numpy as np
import pytest
from tracking_scenes import occluded_square, shifted, texture

from tracking.classical import EpipolarMatcher
from tracking.classical.sgm import aggregate_rays, census, ray_costs, ray_intensity_steps


def test_census_ignores_gain_and_offset_and_counts_neighbours() -> None:
    img = texture((40, 60), seed=4)
    brighter = img.astype(np.float32) * 0.8 + 30.0
    assert np.array_equal(census(img, 3)[5:-5, 5:-5], census(brighter, 3)[5:-5, 5:-5])
    spot = np.full((9, 9), 100, np.uint8)
    spot[4, 4] = 200  # every neighbour darker than the centre
    assert np.bitwise_count(census(spot, 3))[4, 4] == 48
    assert np.bitwise_count(census(spot, 1))[4, 4] == 8
    with pytest.raises(ValueError, match="radius"):
        census(img, 4)


def test_aggregated_rays_find_a_constant_shift_and_outvote_one_bad_pixel() -> None:
    left = texture((80, 160), seed=6)
    right = shifted(left, -17.0, 0.0)
    codes_l, codes_r = census(left, 3), census(right, 3)
    px, py = np.array([90, 120]), np.array([40, 40])
    lo, hi = np.zeros(2, np.int64), np.array([40, 40])
    cost = ray_costs(codes_l, codes_r, px, py, lo, hi, 41, 8, 12, sign=1)
    assert cost.shape == (2, 8, 13, 41)
    cost[:, :, -1, :] = 20.0
    cost[:, :, -1, 30] = 0.0  # the points' own pixel prefers a wrong disparity
    steps = ray_intensity_steps(left, px, py, 8, 12)
    assert np.argmin(cost[:, 0, -1], axis=1).tolist() == [30, 30]
    total = aggregate_rays(cost, steps, 15.0, 200.0, 8.0)
    assert np.argmin(total, axis=1).tolist() == [17, 17]
    beyond = ray_costs(codes_l, codes_r, px, py, lo, np.array([10, 10]), 41, 8, 12, sign=1)
    assert np.all(beyond[..., 11:] >= 1e3)  # outside the range costs the most


@pytest.mark.parametrize("disparity_px", [12.0, 37.25])
def test_aggregate_mode_sub_pixel_disparity(disparity_px: float) -> None:
    left = texture((200, 400), seed=1)
    right = shifted(left, -disparity_px, 0.0)
    gx, gy = np.meshgrid(np.linspace(120, 380, 5), np.linspace(20, 180, 5))
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    res = EpipolarMatcher(aggregate=True, max_disparity_px=60).match(left, right, pts)
    assert res.valid.all() and np.all(res.score > 0.9)
    d = pts[:, 0] - res.points_right_xy[:, 0]
    assert np.max(np.abs(d - disparity_px)) < 0.1
    lo, hi = np.full(len(pts), 0.0), np.full(len(pts), disparity_px - 5)
    assert not EpipolarMatcher(aggregate=True).match_in_range(left, right, pts, lo, hi).valid.any()


def test_aggregate_mode_fills_occluded_points_from_the_background() -> None:
    left, right = occluded_square()  # left columns 130..150 hidden from the right view
    pts = np.array([[140.0, 60.0], [100.0, 60.0], [200.0, 60.0], [10.0, 60.0]])
    res = EpipolarMatcher(
        patch_radius=3, max_disparity_px=60, aggregate=True, fill_occlusions=True
    ).match(left, right, pts)
    assert res.valid.tolist() == [False, True, True, False]  # hidden; x=10: match off the image
    d = pts[:, 0] - res.points_right_xy[:, 0]
    assert np.allclose(d, [20.0, 20.0, 40.0, 20.0], atol=0.3)
