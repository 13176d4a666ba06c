"""Rectify only the part of a raw image that is needed: a box of rows and columns, remapped
with the matching slice of the full rectification maps (a 1080p full remap costs milliseconds)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tracking.geometry import Side, StereoGeometry


@dataclass(frozen=True)
class Box:
    """A pixel box [x0, x1) x [y0, y1) in rectified image coordinates."""

    x0: int
    y0: int
    x1: int
    y1: int

    @property
    def origin(self) -> np.ndarray:
        """(x0, y0) as a float vector, to move points into and out of the box."""
        return np.array([self.x0, self.y0], dtype=np.float64)

    @property
    def empty(self) -> bool:
        """True when the box holds no pixel."""
        return self.x1 <= self.x0 or self.y1 <= self.y0


def clip_box(x0: float, y0: float, x1: float, y1: float, size: tuple[int, int]) -> Box:
    """Integer box covering [x0, x1] x [y0, y1], clipped to an image of (width, height)."""
    w, h = size
    return Box(
        max(int(np.floor(x0)), 0), max(int(np.floor(y0)), 0),
        min(int(np.ceil(x1)) + 1, w), min(int(np.ceil(y1)) + 1, h),
    )  # fmt: skip


class BandRectifier:
    """Rectifies boxes of raw left/right images using sub-maps of the cached full maps."""

    def __init__(self, geometry: StereoGeometry) -> None:
        self.geometry = geometry
        self._maps = {side: geometry.rectification_maps(side) for side in ("left", "right")}

    def rectify(self, raw: np.ndarray, side: Side, box: Box) -> np.ndarray:
        """The rectified pixels of `box` from the raw image of `side`."""
        if box.empty:
            raise ValueError(f"empty rectification box {box}")
        m1, m2 = self._maps[side]
        sub1 = m1[box.y0 : box.y1, box.x0 : box.x1]
        sub2 = m2[box.y0 : box.y1, box.x0 : box.x1]
        return cv2.remap(raw, sub1, sub2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
