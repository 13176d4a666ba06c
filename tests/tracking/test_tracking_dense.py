"""Dense semi-global matching: costs indexed from either view, disparities of a shifted
texture, and the left-right check next to the band the right camera does not see."""

from __future__ import annotations

import numpy as np
from tracking_scenes import shifted, texture

from tracking.classical.dense import (
    ad_census_costs,
    as_right_reference,
    dense_disparities,
    left_right_consistent,
)


def test_right_reference_reindexes_the_same_costs() -> None:
    rng = np.random.default_rng(0)
    cost = rng.random((4, 30, 6)).astype(np.float32)
    out = as_right_reference(cost, d_lo=2, outside_cost=9.0)
    for k in range(6):
        d = 2 + k
        assert np.array_equal(out[:, : 30 - d, k], cost[:, d:, k])
        assert np.all(out[:, 30 - d :, k] == 9.0)


def test_costs_are_lowest_at_the_true_shift_and_fixed_off_the_image() -> None:
    left = texture((60, 120), seed=2)
    right = shifted(left, -9.0, 0.0)
    cost = ad_census_costs(left, right, left, right, d_lo=0, n_disp=20)
    assert cost.shape == (60, 120, 20)
    inner = cost[10:-10, 30:-10]
    assert np.mean(np.argmin(inner, axis=2) == 9) > 0.95
    assert np.all(cost[:, :5, 5:] == 1.0)  # left columns < d have no match in the right image


def test_dense_disparities_of_a_shifted_texture_and_their_left_right_check() -> None:
    left = texture((80, 200), seed=3)
    right = shifted(left, -14.25, 0.0)
    disp_l, disp_r = dense_disparities(left, right, left, right, 4, 30, 1.0, 10.0, 8.0)
    # parabola sub-pixel peaks of SGM costs lean towards whole pixels: a quarter pixel is coarse
    assert np.median(np.abs(disp_l[10:-10, 40:-10] - 14.25)) < 0.3
    assert np.median(np.abs(disp_r[10:-10, 10:-40] - 14.25)) < 0.3
    assert np.mean(np.abs(disp_l[10:-10, 40:-10] - 14.25) < 0.5) > 0.95
    ok = left_right_consistent(disp_l, disp_r, 0.5)
    assert ok[10:-10, 40:-10].mean() > 0.97
    assert not ok[:, :12].any()  # their matches fall off the right image
    bad = disp_l.copy()
    bad[30:40, 100:110] += 3.0  # a disparity the right view does not repeat
    assert not left_right_consistent(bad, disp_r, 0.5)[30:40, 100:110].any()


def test_extra_costs_join_the_aggregation_in_each_view() -> None:
    left = texture((60, 160), seed=5)
    right = shifted(left, -10.0, 0.0)
    extra = np.zeros((60, 160, 20), np.float32)
    extra[..., 10] = 5.0  # forbid the true shift (k = 10 with d_lo = 0) in the left view only
    extra_right = np.zeros_like(extra)
    disp_l, disp_r = dense_disparities(
        left, right, left, right, 0, 20, 1.0, 10.0, 8.0, extra_costs=(extra, extra_right)
    )
    inner = (slice(10, -10), slice(40, -10))
    assert np.mean(np.abs(disp_l[inner] - 10.0) < 0.5) < 0.05
    assert np.mean(np.abs(disp_r[10:-10, 10:-40] - 10.0) < 0.5) > 0.95
    assert not left_right_consistent(disp_l, disp_r, 0.5)[inner].any()
