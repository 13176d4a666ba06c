"""ZNCC of many small patches along image rows at once (numpy), for the sparse stereo search:
one call per frame instead of one OpenCV call per point and window."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view


def _box_sums(strips: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Sum and sum of squares of every size x size window along the strips (N, size, W)."""
    col = strips.sum(axis=1, dtype=np.float64)
    col2 = np.square(strips, dtype=np.float64).sum(axis=1)
    zero = np.zeros((len(strips), 1))
    c1 = np.cumsum(np.concatenate([zero, col], axis=1), axis=1)
    c2 = np.cumsum(np.concatenate([zero, col2], axis=1), axis=1)
    return c1[:, size:] - c1[:, :-size], c2[:, size:] - c2[:, :-size]


def row_zncc_batch(
    src32: np.ndarray,
    dst32: np.ndarray,
    centres: np.ndarray,
    x_lo: np.ndarray,
    n_steps: np.ndarray,
    radius: int,
) -> tuple[np.ndarray, np.ndarray]:
    """ZNCC of the patch at each centre (x, y) of `src32` against patches centred at
    (x_lo + k, y), k < n_steps, of `dst32` (float32 grey). Returns curves (N, max n_steps),
    -inf past each point's own n_steps, and each source patch's standard deviation."""
    size = 2 * radius + 1
    n = len(centres)
    n_max = int(n_steps.max())
    width = n_max + 2 * radius
    tpl = np.empty((n, size, size), np.float32)
    strips = np.empty((n, size, width), np.float32)
    for i in range(n):
        x, y = float(centres[i, 0]), float(centres[i, 1])
        tpl[i] = cv2.getRectSubPix(src32, (size, size), (x, y))
        cx = float(x_lo[i]) + 0.5 * (n_max - 1)
        strips[i] = cv2.getRectSubPix(dst32, (width, size), (cx, y))
    tz = tpl.reshape(n, -1).astype(np.float64)
    tz -= tz.mean(axis=1, keepdims=True)
    t_norm = np.sqrt(np.sum(tz * tz, axis=1))
    tn = (tz / np.maximum(t_norm, 1e-9)[:, None]).astype(np.float32)
    windows = sliding_window_view(strips, size, axis=2)  # (N, size, n_max, size)
    stacked = windows.transpose(0, 2, 1, 3).reshape(n, n_max, size * size)
    num = np.matmul(stacked, tn[:, :, None])[:, :, 0].astype(np.float64)
    s1, s2 = _box_sums(strips, size)
    var = s2 - s1 * s1 / (size * size)
    curves = num / np.sqrt(np.maximum(var, 1e-6))
    curves[np.arange(n_max)[None, :] >= n_steps[:, None]] = -np.inf
    return curves, t_norm / size
