"""Cost-volume filtering: the colour-guided filter against its per-window definition and at a
colour edge, the truncated colour and gradient costs, and disparities of a shifted texture."""

from __future__ import annotations

import cv2
import numpy as np
from tracking_scenes import shifted, texture

from tracking.classical.costfilter import (
    HOSNI_ALPHA,
    HOSNI_TAU_COLOUR,
    HOSNI_TAU_GRADIENT,
    GuidedFilter,
    colour_gradient_costs,
    filtered_disparities,
)
from tracking.classical.dense import left_right_consistent


def _direct_guided_filter(guide: np.ndarray, p: np.ndarray, r: int, eps: float, y: int, x: int):
    """He et al.'s output at (y, x): the mean over the windows covering it of each window's
    least-squares affine model of p in the guide's colour."""
    total = 0.0
    for cy in range(y - r, y + r + 1):
        for cx in range(x - r, x + r + 1):
            g = guide[cy - r : cy + r + 1, cx - r : cx + r + 1].reshape(-1, 3).astype(np.float64)
            q = p[cy - r : cy + r + 1, cx - r : cx + r + 1].reshape(-1).astype(np.float64)
            mu = g.mean(axis=0)
            cov = np.cov(g.T, bias=True) + eps * np.eye(3)
            a = np.linalg.solve(cov, (g * q[:, None]).mean(axis=0) - mu * q.mean())
            total += a @ guide[y, x] + q.mean() - a @ mu
    return total / (2 * r + 1) ** 2


def test_guided_filter_matches_its_definition() -> None:
    rng = np.random.default_rng(0)
    guide = rng.random((30, 36, 3)).astype(np.float32)
    p = rng.random((30, 36)).astype(np.float32)
    f = GuidedFilter(guide, 3, 1e-2)
    out = f(p)
    for y, x in [(10, 12), (15, 20), (20, 25)]:
        assert abs(out[y, x] - _direct_guided_filter(guide, p, 3, 1e-2, y, x)) < 1e-4
    stacked = f(np.stack([p, 2 * p + 1], axis=2))  # channels filtered independently
    assert np.allclose(stacked[..., 0], out, atol=1e-5)
    assert np.allclose(stacked[..., 1], 2 * out + 1, atol=1e-4)


def test_guided_filter_keeps_a_colour_edge_that_a_box_filter_blurs() -> None:
    guide = np.zeros((40, 60, 3), np.float32)
    guide[:, 30:] = (0.9, 0.2, 0.6)
    rng = np.random.default_rng(1)
    p = np.where(np.arange(60) < 30, 0.0, 1.0)[None, :].repeat(40, axis=0)
    noisy = (p + rng.normal(0, 0.05, p.shape)).astype(np.float32)
    out = GuidedFilter(guide, 9, 1e-4)(noisy)
    box = cv2.blur(noisy, (19, 19))
    band = slice(26, 34)  # the columns next to the edge
    assert np.abs(out[:, band] - p[:, band]).max() < 0.1
    assert np.abs(box[:, band] - p[:, band]).max() > 0.3
    assert out[:, 35:].std() < noisy[:, 35:].std() / 3  # and it smooths within a region


def test_costs_are_lowest_at_the_shift_and_truncated_off_the_image() -> None:
    left = cv2.cvtColor(texture((50, 120), seed=4), cv2.COLOR_GRAY2BGR)
    right = np.roll(left, -7, axis=1)
    cost = colour_gradient_costs(left, right, d_lo=2, n_disp=12)
    assert cost.shape == (50, 120, 12)
    assert np.mean(np.argmin(cost[:, 20:100], axis=2) == 5) > 0.9
    worst = (1 - HOSNI_ALPHA) * HOSNI_TAU_COLOUR + HOSNI_ALPHA * HOSNI_TAU_GRADIENT
    assert np.allclose(cost[:, :2], worst) and cost.max() <= worst + 1e-7


def test_filtered_disparities_of_a_shifted_texture() -> None:
    left = cv2.cvtColor(texture((80, 200), seed=6), cv2.COLOR_GRAY2BGR)
    right = shifted(left, -21.5, 0.0)
    disp_l, disp_r = filtered_disparities(left, right, 10, 25)
    inner = np.abs(disp_l[10:-10, 45:-10] - 21.5)
    assert np.median(inner) < 0.3 and np.mean(inner < 1.0) > 0.97
    assert np.median(np.abs(disp_r[10:-10, 10:-45] - 21.5)) < 0.3
    assert left_right_consistent(disp_l, disp_r, 0.5)[10:-10, 45:-10].mean() > 0.95
