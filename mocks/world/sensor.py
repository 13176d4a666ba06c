"""Sensor effects applied to a rendered frame: read noise and the virtual occlusion mask."""

from __future__ import annotations

import cv2
import numpy as np

from mocks.world.config import MaskConfig


def mask_image(mask: MaskConfig | None, size: tuple[int, int]) -> np.ndarray | None:
    """(H, W, 3) uint8 keep-mask (255 visible, 0 occluded), or None when nothing is masked."""
    if mask is None or (mask.border_px == 0 and mask.polygon_px is None):
        return None
    w, h = size
    keep = np.full((h, w), 255, np.uint8)
    b = mask.border_px
    if b:
        keep[:b], keep[-b:], keep[:, :b], keep[:, -b:] = 0, 0, 0, 0
    if mask.polygon_px is not None:
        poly = np.round(np.asarray(mask.polygon_px) * 16).astype(np.int32)
        cv2.fillPoly(keep, [poly], 0, cv2.LINE_8, shift=4)
    return cv2.cvtColor(keep, cv2.COLOR_GRAY2BGR)


class Sensor:
    """Adds seeded Gaussian read noise (DN) and blacks out the mask, in place and in two passes."""

    def __init__(self, noise_sigma: float, keep: np.ndarray | None, size: tuple[int, int]):
        self.noise_sigma = noise_sigma
        self.keep = keep
        self._noise = np.empty((size[1], size[0], 3), np.int16)

    def apply(self, image: np.ndarray, seed: int) -> np.ndarray:
        """Noise drawn from cv2's RNG seeded with `seed`, so a frame is reproducible."""
        if self.noise_sigma > 0:
            cv2.setRNGSeed(seed)
            cv2.randn(self._noise, 0.0, self.noise_sigma)
            image = cv2.add(image, self._noise, dtype=cv2.CV_8U)
        if self.keep is not None:
            image = cv2.bitwise_and(image, self.keep)
        return image
