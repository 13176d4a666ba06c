"""Answers for points without a left-right consistent disparity (hidden in the right view, off
its edge, or mismatched): the disparity plane of their colour segment, fitted robustly to the
segment's consistent pixels, or else the background (smaller) disparity of the nearest
consistent pixels on the row.

A surface of one colour is mostly one plane in disparity, so its visible part predicts the
part the right camera cannot see.
"""

from __future__ import annotations

import numpy as np

RANSAC_TRIALS = 64
MIN_PLANE_PIXELS = 20  # consistent inliers a plane needs


def colour_segments(image: np.ndarray, scale: float, min_size: int) -> np.ndarray:
    """Graph-based over-segmentation (Felzenszwalb) of an H x W x 3 or H x W image: labels
    (H, W) from 0."""
    from skimage.segmentation import felzenszwalb  # imported here: slow, and offline mode only

    channel_axis = -1 if image.ndim == 3 else None
    return felzenszwalb(image, scale=scale, sigma=0.5, min_size=min_size, channel_axis=channel_axis)


def fit_plane(
    xs: np.ndarray, ys: np.ndarray, d: np.ndarray, tolerance_px: float, rng: np.random.Generator
) -> tuple[np.ndarray, int]:
    """RANSAC plane d = a x + b y + c (then least squares on its inliers); returns the
    coefficients and the inlier count (0 and nan coefficients when no plane exists)."""
    a = np.column_stack([xs, ys, np.ones(len(xs))]).astype(np.float64)
    if len(d) < 3:
        return np.full(3, np.nan), 0
    picks = np.array([rng.choice(len(d), 3, replace=False) for _ in range(RANSAC_TRIALS)])
    mats, rhs = a[picks], d[picks]
    ok = np.abs(np.linalg.det(mats)) > 1e-6
    if not np.any(ok):
        return np.full(3, np.nan), 0
    planes = np.linalg.solve(mats[ok], rhs[ok][..., None])[..., 0]
    inliers = np.abs(planes @ a.T - d[None, :]) <= tolerance_px
    best = inliers[np.argmax(inliers.sum(axis=1))]
    coef, *_ = np.linalg.lstsq(a[best], d[best], rcond=None)
    return coef, int(best.sum())


def row_background_fill(
    disparity: np.ndarray, consistent: np.ndarray, px: np.ndarray, py: np.ndarray
) -> np.ndarray:
    """For pixels (px, py): the smaller disparity of the nearest consistent pixels left and
    right on the row (what hides a point is nearer than it), nan where the row has none."""
    out = np.full(len(px), np.nan)
    for i, (x, y) in enumerate(zip(px, py, strict=True)):
        cols = np.flatnonzero(consistent[y])
        if len(cols) == 0:
            continue
        j = np.searchsorted(cols, x)
        near = [disparity[y, cols[k]] for k in (j - 1, j) if 0 <= k < len(cols)]
        out[i] = min(near)
    return out


def segment_fill(
    disparity: np.ndarray,
    consistent: np.ndarray,
    labels: np.ndarray,
    px: np.ndarray,
    py: np.ndarray,
    tolerance_px: float,
    min_support: float,
    seed: int = 0,
) -> np.ndarray:
    """Disparities for the pixels (px, py): their segment's plane where at least `min_support`
    of the segment's pixels are consistent inliers of it, else `row_background_fill`. Each
    segment's fit draws from its own random stream, so a pixel's answer does not depend on
    which other pixels are asked for."""
    out = row_background_fill(disparity, consistent, px, py)
    wanted = labels[py, px]
    for label in np.unique(wanted):
        ys, xs = np.nonzero(labels == label)
        keep = consistent[ys, xs]
        rng = np.random.default_rng((seed, int(label)))
        coef, support = fit_plane(
            xs[keep], ys[keep], disparity[ys[keep], xs[keep]], tolerance_px, rng
        )
        if support < max(MIN_PLANE_PIXELS, min_support * len(xs)):
            continue
        sel = wanted == label
        out[sel] = coef[0] * px[sel] + coef[1] * py[sel] + coef[2]
    return out
