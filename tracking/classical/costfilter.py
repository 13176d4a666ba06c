"""Cost-volume filtering (Hosni et al. 2013): truncated colour and x-gradient matching costs,
each disparity slice smoothed by the colour-guided filter (He et al.) of the reference view,
so that the support of a pixel follows its colour region and stops at depth edges.

Memory: a few float32 volumes of rows x width x disparities, as in `tracking.classical.dense`
(the filter's temporaries are bounded by filtering a few disparities at a time).
"""

from __future__ import annotations

import cv2
import numpy as np

from tracking.classical.dense import as_right_reference, winner_disparity

HOSNI_ALPHA = 0.9  # weight of the gradient term (colour: 1 - alpha)
HOSNI_TAU_COLOUR = 7.0 / 255.0  # truncation of the colour difference (images on 0..1)
HOSNI_TAU_GRADIENT = 2.0 / 255.0  # truncation of the x-gradient difference
HOSNI_RADIUS, HOSNI_EPS = 9, 1e-4  # guided filter window radius (px) and regularisation
SLICES_PER_PASS = 16  # disparities filtered together


def _box(image: np.ndarray, radius: int) -> np.ndarray:
    """Mean over the (2r+1)^2 window, per channel (any number of channels)."""
    size = 2 * radius + 1
    return cv2.boxFilter(image, -1, (size, size), borderType=cv2.BORDER_REFLECT)


class GuidedFilter:
    """He et al.'s edge-preserving filter with a colour (H x W x 3, 0..1) guide: the output is
    locally an affine function of the guide. The guide's statistics are computed once, so that
    filtering each of many inputs (cost slices) costs a handful of box filters."""

    def __init__(self, guide: np.ndarray, radius: int, eps: float) -> None:
        g = guide.astype(np.float32)
        if g.ndim == 2:
            g = g[..., None]
        self._guide, self._radius = g, radius
        self._mean = _box(g, radius).reshape(g.shape)
        c = g.shape[2]
        pairs = [(i, j) for i in range(c) for j in range(i, c)]
        second = _box(np.stack([g[..., i] * g[..., j] for i, j in pairs], axis=2), radius).reshape(
            *g.shape[:2], len(pairs)
        )
        cov = np.empty((*g.shape[:2], c, c), np.float32)
        for n, (i, j) in enumerate(pairs):
            cov[..., i, j] = cov[..., j, i] = (
                second[..., n] - self._mean[..., i] * self._mean[..., j]
            )
        cov += eps * np.eye(c, dtype=np.float32)
        self._inv = np.linalg.inv(cov).astype(np.float32)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """Filter an H x W or H x W x D float input, each channel guided by the same image."""
        flat = p.ndim == 2
        q = p[..., None] if flat else p
        h, w, d = q.shape
        q = q.astype(np.float32)
        mean_p = _box(q, self._radius).reshape(h, w, d)
        c = self._guide.shape[2]
        cov_ip = np.empty((h, w, c, d), np.float32)
        for i in range(c):
            prod = q * self._guide[..., i : i + 1]
            cov_ip[:, :, i] = _box(prod, self._radius).reshape(h, w, d)
            cov_ip[:, :, i] -= self._mean[..., i : i + 1] * mean_p
        a = np.einsum("hwij,hwjd->hwid", self._inv, cov_ip)  # (h, w, c, d)
        b = mean_p - np.einsum("hwi,hwid->hwd", self._mean, a)
        out = _box(b, self._radius).reshape(h, w, d)
        for i in range(c):
            out += (
                _box(np.ascontiguousarray(a[:, :, i]), self._radius).reshape(h, w, d)
                * (self._guide[..., i : i + 1])
            )
        return out[..., 0] if flat else out


def truncated_maximum(
    alpha: float = HOSNI_ALPHA,
    tau_colour: float = HOSNI_TAU_COLOUR,
    tau_gradient: float = HOSNI_TAU_GRADIENT,
) -> float:
    """The largest cost `colour_gradient_costs` gives (both terms at their truncation)."""
    return (1.0 - alpha) * tau_colour + alpha * tau_gradient


def gradient_x(grey: np.ndarray) -> np.ndarray:
    """Central-difference x-gradient of a 0..1 float image (as in Hosni's cost)."""
    return cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=1, scale=0.5, borderType=cv2.BORDER_REFLECT)


def colour_gradient_costs(
    left: np.ndarray,
    right: np.ndarray,
    d_lo: int,
    n_disp: int,
    alpha: float = HOSNI_ALPHA,
    tau_colour: float = HOSNI_TAU_COLOUR,
    tau_gradient: float = HOSNI_TAU_GRADIENT,
) -> np.ndarray:
    """Cost volume (H, W, n_disp) of left pixel x against right pixel x - (d_lo + k) on 0..1
    images: (1 - alpha) min(mean |colour diff|, tau_colour) + alpha min(|grad_x diff|,
    tau_gradient). Matches off the right image cost the truncated maximum."""
    lf = _unit(left)
    rf = _unit(right)
    gl = gradient_x(_grey(lf))
    gr = gradient_x(_grey(rf))
    h, w = gl.shape
    worst = truncated_maximum(alpha, tau_colour, tau_gradient)
    cost = np.full((h, w, n_disp), worst, np.float32)
    for k in range(n_disp):
        d = d_lo + k
        if d >= w:
            break
        colour = np.minimum(np.abs(lf[:, d:] - rf[:, : w - d]).mean(axis=2), tau_colour)
        grad = np.minimum(np.abs(gl[:, d:] - gr[:, : w - d]), tau_gradient)
        cost[:, d:, k] = (1.0 - alpha) * colour + alpha * grad
    return cost


def _unit(image: np.ndarray) -> np.ndarray:
    """An 8-bit BGR or grey image as H x W x C float32 on 0..1."""
    f = image.astype(np.float32) / 255.0
    return f if f.ndim == 3 else f[..., None]


def _grey(unit: np.ndarray) -> np.ndarray:
    """Grey of a 0..1 H x W x C image (BGR weights when C == 3)."""
    if unit.shape[2] == 1:
        return np.ascontiguousarray(unit[..., 0])
    return cv2.cvtColor(unit, cv2.COLOR_BGR2GRAY)


def filtered_costs(
    left: np.ndarray,
    right: np.ndarray,
    d_lo: int,
    n_disp: int,
    radius: int = HOSNI_RADIUS,
    eps: float = HOSNI_EPS,
) -> tuple[np.ndarray, np.ndarray]:
    """`colour_gradient_costs` indexed by the left and by the right pixel (see
    `tracking.classical.dense.as_right_reference`), each filtered with its own view as the
    guide and scaled by the truncated maximum (0..1: a match off the image costs 1)."""
    cost = colour_gradient_costs(left, right, d_lo, n_disp)
    worst = truncated_maximum()
    cost_right = as_right_reference(cost, d_lo, outside_cost=worst)
    cost = _filter_slices(GuidedFilter(_unit(left), radius, eps), cost)
    cost_right = _filter_slices(GuidedFilter(_unit(right), radius, eps), cost_right)
    return cost / worst, cost_right / worst


def _filter_slices(gf: GuidedFilter, cost: np.ndarray) -> np.ndarray:
    """`gf` applied to a cost volume SLICES_PER_PASS disparities at a time (bounds the
    temporaries of the filter to a few volumes of that depth)."""
    out = np.empty_like(cost)
    for k in range(0, cost.shape[2], SLICES_PER_PASS):
        out[..., k : k + SLICES_PER_PASS] = gf(
            np.ascontiguousarray(cost[..., k : k + SLICES_PER_PASS])
        )
    return out


def filtered_disparities(
    left: np.ndarray,
    right: np.ndarray,
    d_lo: int,
    n_disp: int,
    radius: int = HOSNI_RADIUS,
    eps: float = HOSNI_EPS,
) -> tuple[np.ndarray, np.ndarray]:
    """Left-view and right-view disparity maps: the winners of `filtered_costs` (parabola
    sub-pixel), for a left-right check."""
    cost, cost_right = filtered_costs(left, right, d_lo, n_disp, radius, eps)
    return winner_disparity(cost, d_lo), winner_disparity(cost_right, d_lo)
