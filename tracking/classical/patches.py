"""Small image helpers shared by the classical trackers: grey conversion, sub-pixel peaks."""

from __future__ import annotations

import cv2
import numpy as np


def to_grey(image: np.ndarray) -> np.ndarray:
    """H x W x 3 BGR or H x W grey, 8 bits -> H x W uint8 grey. Other depths are refused: a
    16-bit or 0..1 float image clipped to 0..255 would leave no texture to track."""
    if image.dtype != np.uint8:
        raise ValueError(
            f"expected an 8-bit (uint8) image, got {image.dtype}: scale it to 0..255 first"
        )
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    raise ValueError(f"expected an H x W x 3 or H x W image, got shape {image.shape}")


def parabola_peak(values: np.ndarray, index: int | np.integer) -> float:
    """Sub-sample offset (-0.5..0.5) of the peak at `index` from a parabola through 3 samples."""
    if index <= 0 or index >= len(values) - 1:
        return 0.0
    a, b, c = float(values[index - 1]), float(values[index]), float(values[index + 1])
    den = a - 2.0 * b + c
    if den >= 0.0:
        return 0.0
    return min(max(0.5 * (a - c) / den, -0.5), 0.5)


def parabola_offsets(curves: np.ndarray, k: np.ndarray) -> np.ndarray:
    """`parabola_peak` for each row of `curves` (N, M) at its peak index k (N,); rows may be
    padded with -inf past their end."""
    n, m = curves.shape
    rows = np.arange(n)
    inner = (k > 0) & (k < m - 1)
    a = curves[rows, np.clip(k - 1, 0, m - 1)]
    b = curves[rows, k]
    c = curves[rows, np.clip(k + 1, 0, m - 1)]
    inner &= np.isfinite(a) & np.isfinite(c)
    den = np.where(inner, a - 2.0 * b + c, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where(den < 0, 0.5 * (a - c) / np.where(den < 0, den, -1.0), 0.0)
    return np.clip(np.where(inner, off, 0.0), -0.5, 0.5)
