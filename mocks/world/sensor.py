"""Sensor effects applied to a rendered frame: read noise and the virtual occlusion mask."""

from __future__ import annotations

import cv2
import numpy as np

from mocks.world.config import MaskConfig

BANK_PAD = 64  # distinct noise windows per axis in the bank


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
    """Gaussian read noise (DN) and the mask, applied in a few saturating uint8 passes.

    Drawing 6 M normal samples per frame costs more than the rest of the render, so the noise comes
    from a seeded bank of per-pixel samples, read at a frame-seeded offset (4096 distinct windows):
    independent of the scene and of motion, like read noise.
    """

    def __init__(
        self, noise_sigma: float, keep: np.ndarray | None, size: tuple[int, int], seed: int
    ):
        self.keep = keep
        self.size = size
        self._bank: tuple[np.ndarray, np.ndarray] | None = None
        if noise_sigma > 0:
            w, h = size
            rng = np.random.default_rng(seed)
            n = np.rint(rng.normal(0.0, noise_sigma, (h + BANK_PAD, 3 * (w + BANK_PAD))))
            n = np.clip(n, -255, 255).astype(np.int16)
            self._bank = (
                np.clip(n, 0, None).astype(np.uint8),
                np.clip(-n, 0, None).astype(np.uint8),
            )

    def apply(self, image: np.ndarray, seed: int) -> np.ndarray:
        """The noisy, masked frame; the same `seed` gives the same noise."""
        if self._bank is not None:
            w, h = self.size
            dy, dx = seed % BANK_PAD, 3 * ((seed // BANK_PAD) % BANK_PAD)
            pos, neg = (b[dy : dy + h, dx : dx + 3 * w].reshape(h, w, 3) for b in self._bank)
            image = cv2.subtract(cv2.add(image, pos), neg)
        if self.keep is not None:
            image = cv2.bitwise_and(image, self.keep)
        return image
