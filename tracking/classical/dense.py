"""Dense semi-global matching of a rectified pair (AD-census costs, 8 paths), from either view:
the dense context that the segment-refined sparse mode of the epipolar matcher reads its
answers from.

Memory: a few float32 volumes of rows x width x disparities (about 0.1 GB each for a
500 x 741 crop and 64 disparities), so callers crop to the rows they need.
"""

from __future__ import annotations

import numpy as np

from tracking.classical.patches import parabola_offsets
from tracking.classical.sgm import census

PATHS_8 = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, -1), (1, -1), (-1, 1))


def ad_census_costs(
    left: np.ndarray,
    right: np.ndarray,
    left8: np.ndarray,
    right8: np.ndarray,
    d_lo: int,
    n_disp: int,
    census_radius: int = 3,
    census_scale: float = 30.0,
    intensity_scale: float = 10.0,
    outside_cost: float = 1.0,
) -> np.ndarray:
    """Cost volume (H, W, n_disp) of left pixel x against right pixel x - (d_lo + k): robust sum
    of census Hamming distance and mean absolute colour difference, each mapped to 0..1 by
    1 - exp(-c / scale) (census: gain-proof; colour: sharp at depth edges). Matches falling
    off the right image cost `outside_cost`, a typical mismatch, so that SGM carries the
    neighbours' disparity into the band the right camera does not see."""
    codes_l, codes_r = census(left8, census_radius), census(right8, census_radius)
    colour_l = left.astype(np.float32).reshape(left.shape[0], left.shape[1], -1)
    colour_r = right.astype(np.float32).reshape(colour_l.shape)
    h, w = left8.shape
    cost = np.full((h, w, n_disp), outside_cost, np.float32)
    for k in range(n_disp):
        d = d_lo + k
        if d >= w:
            break
        ham = np.bitwise_count(codes_l[:, d:] ^ codes_r[:, : w - d]).astype(np.float32)
        ad = np.abs(colour_l[:, d:] - colour_r[:, : w - d]).mean(axis=2)
        cost[:, d:, k] = 2.0 - np.exp(-ham / census_scale) - np.exp(-ad / intensity_scale)
    return cost


def as_right_reference(cost: np.ndarray, d_lo: int, outside_cost: float = 1.0) -> np.ndarray:
    """The same costs indexed by the right pixel: out[y, x_r, k] = cost[y, x_r + d_lo + k, k]."""
    h, w, n_disp = cost.shape
    out = np.full_like(cost, outside_cost)
    for k in range(n_disp):
        d = d_lo + k
        if d < w:
            out[:, : w - d, k] = cost[:, d:, k]
    return out


def _path_step(
    prev: np.ndarray,
    grey_here: np.ndarray,
    grey_prev: np.ndarray,
    p1: float,
    p2: float,
    gamma: float,
) -> np.ndarray:
    """SGM recursion term min(L, L(d +- 1) + p1, min L + p2') - min L for one step along a path;
    p2' falls across intensity steps (depth edges usually are intensity edges)."""
    best = prev.min(axis=1, keepdims=True)
    jump = np.maximum(p1, p2 / (1.0 + np.abs(grey_here - grey_prev) / gamma))[:, None]
    near = np.minimum(prev[:, :-1], prev[:, 1:]) + p1
    step = prev.copy()
    np.minimum(step[:, 1:], near, out=step[:, 1:])
    np.minimum(step[:, :-1], near, out=step[:, :-1])
    return np.minimum(step, best + jump) - best


def aggregate_paths(
    cost: np.ndarray, grey: np.ndarray, p1: float, p2: float, gamma: float
) -> np.ndarray:
    """Sum of the SGM path costs along the 8 directions (H, W, n_disp), guided by `grey`."""
    h, w, _ = cost.shape
    g = grey.astype(np.float32)
    total = np.zeros_like(cost)
    for dx, dy in PATHS_8:
        if dy == 0:
            cols = range(w) if dx > 0 else range(w - 1, -1, -1)
            prev = None
            for x in cols:
                cur = cost[:, x].copy()
                if prev is not None:
                    cur += _path_step(prev, g[:, x], g[:, x - dx], p1, p2, gamma)
                total[:, x] += cur
                prev = cur
            continue
        rows = range(h) if dy > 0 else range(h - 1, -1, -1)
        prev = None
        for y in rows:
            cur = cost[y].copy()
            if prev is not None:
                if dx == 0:
                    cur += _path_step(prev, g[y], g[y - dy], p1, p2, gamma)
                elif dx > 0:
                    cur[1:] += _path_step(prev[:-1], g[y, 1:], g[y - dy, :-1], p1, p2, gamma)
                else:
                    cur[:-1] += _path_step(prev[1:], g[y, :-1], g[y - dy, 1:], p1, p2, gamma)
            total[y] += cur
            prev = cur
    return total


def winner_disparity(total: np.ndarray, d_lo: int) -> np.ndarray:
    """Sub-pixel disparity (H, W) of the lowest aggregated cost (parabola through 3 samples)."""
    h, w, n_disp = total.shape
    flat = total.reshape(-1, n_disp)
    k = np.argmin(flat, axis=1)
    return (d_lo + k + parabola_offsets(-flat, k)).reshape(h, w)


def dense_disparities(
    left: np.ndarray,
    right: np.ndarray,
    left8: np.ndarray,
    right8: np.ndarray,
    d_lo: int,
    n_disp: int,
    p1: float,
    p2: float,
    gamma: float,
    extra_costs: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Left-view and right-view disparity maps, each aggregated in its own view (two SGM passes)
    so that the left-right check compares two independent estimates. `extra_costs` (indexed
    by the left and by the right pixel) are added to the AD-census costs before aggregation."""
    cost = ad_census_costs(left, right, left8, right8, d_lo, n_disp)
    cost_right = as_right_reference(cost, d_lo)
    if extra_costs is not None:
        cost += extra_costs[0]
        cost_right += extra_costs[1]
    disp_left = winner_disparity(aggregate_paths(cost, left8, p1, p2, gamma), d_lo)
    disp_right = winner_disparity(aggregate_paths(cost_right, right8, p1, p2, gamma), d_lo)
    return disp_left, disp_right


def left_right_consistent(
    disp_left: np.ndarray, disp_right: np.ndarray, tolerance_px: float
) -> np.ndarray:
    """Left pixels whose match lies inside the right image and whose disparity the right view,
    read at the match (linear interpolation), repeats within `tolerance_px`."""
    h, w = disp_left.shape
    x_match = np.arange(w)[None, :] - disp_left
    x0 = np.clip(np.floor(x_match).astype(np.int64), 0, max(w - 2, 0))
    frac = np.clip(x_match - x0, 0.0, 1.0)
    rows = np.arange(h)[:, None]
    x1 = np.minimum(x0 + 1, w - 1)
    back = disp_right[rows, x0] * (1.0 - frac) + disp_right[rows, x1] * frac
    return (x_match >= 0) & (np.abs(back - disp_left) <= tolerance_px)
