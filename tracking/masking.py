"""The virtual mask: black out everything outside a centred window, as an overlay on the images."""

from __future__ import annotations

import numpy as np

from protocol.records import StereoFrame


def window_box(
    image_shape: tuple[int, ...], window_px: tuple[int, int]
) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of a centred window clipped to the image."""
    h, w = image_shape[:2]
    ww, wh = min(window_px[0], w), min(window_px[1], h)
    x0, y0 = (w - ww) // 2, (h - wh) // 2
    return x0, y0, x0 + ww, y0 + wh


def mask_outside(image: np.ndarray, window_px: tuple[int, int]) -> np.ndarray:
    """A copy of `image` with everything outside the centred window set to black."""
    x0, y0, x1, y1 = window_box(image.shape, window_px)
    out = np.zeros_like(image)
    out[y0:y1, x0:x1] = image[y0:y1, x0:x1]
    return out


def mask_frame(frame: StereoFrame, window_px: tuple[int, int] | None) -> StereoFrame:
    """The frame with both images masked (unchanged when `window_px` is None)."""
    if window_px is None:
        return frame
    return StereoFrame(
        mask_outside(frame.left, window_px), mask_outside(frame.right, window_px), frame.meta
    )
