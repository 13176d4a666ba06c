"""Small image helpers shared by the classical trackers: grey conversion, sub-pixel peaks."""

from __future__ import annotations

import cv2
import numpy as np


def to_grey(image: np.ndarray) -> np.ndarray:
    """H x W x 3 BGR or H x W grey -> H x W uint8 grey."""
    if image.ndim == 2:
        return image if image.dtype == np.uint8 else np.clip(image, 0, 255).astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    raise ValueError(f"expected an H x W x 3 or H x W image, got shape {image.shape}")


def parabola_peak(values: np.ndarray, index: int) -> float:
    """Sub-sample offset (-0.5..0.5) of the peak at `index` from a parabola through 3 samples."""
    if index <= 0 or index >= len(values) - 1:
        return 0.0
    a, b, c = float(values[index - 1]), float(values[index]), float(values[index + 1])
    den = a - 2.0 * b + c
    if den >= 0.0:
        return 0.0
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))


def row_zncc(
    template_img: np.ndarray,
    search_img: np.ndarray,
    x: float,
    y: float,
    x_lo: float,
    n_steps: int,
    radius: int,
) -> np.ndarray:
    """ZNCC of the patch at (x, y) in `template_img` against patches centred at
    (x_lo + k, y), k = 0..n_steps-1, in `search_img` (both float32 grey)."""
    size = 2 * radius + 1
    tpl = cv2.getRectSubPix(template_img, (size, size), (x, y))
    width = n_steps + 2 * radius
    strip = cv2.getRectSubPix(search_img, (width, size), (x_lo + 0.5 * (n_steps - 1), y))
    return cv2.matchTemplate(strip, tpl, cv2.TM_CCOEFF_NORMED)[0]
