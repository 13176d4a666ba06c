"""Motion blur as the time average over the exposure, built by repeated halving.

The frame rendered at the first sub-exposure instant is averaged with itself displaced by the
per-pixel image motion f(x) over the exposure: pass k averages J(x) and J(x - f(x) / 2^k), so K passes
average 2^K evenly spaced instants. This is the sub-exposure average that a camera integrates, at
log2 of its cost; f comes from the real motion (the surface points projected at the exposure's start
and end), so blur length and direction follow the pose, and the field varies across the image (e.g.
radially for motion along the optical axis).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

TAP_SPACING_PX = 0.75  # instants closer than this in the image add nothing visible
MAX_PASSES = 7


def passes_for(max_motion_px: float) -> int:
    """Halving passes needed so neighbouring instants are at most TAP_SPACING_PX apart."""
    if max_motion_px <= TAP_SPACING_PX:
        return 0
    return min(MAX_PASSES, math.ceil(math.log2(max_motion_px / TAP_SPACING_PX)))


def first_instant(passes: int) -> float:
    """Exposure fraction (0..1) of the first of the 2^passes instants, centred in its slot."""
    return 0.5 / (1 << passes)


def motion_blur(
    image: np.ndarray, flow_px: np.ndarray, identity: np.ndarray, passes: int
) -> np.ndarray:
    """Average `image` (the first instant) over the motion `flow_px` (H, W, 2) with `passes` halvings."""
    out = image
    for k in range(1, passes + 1):
        sample_map = cv2.scaleAdd(flow_px, -1.0 / (1 << k), identity)
        shifted = cv2.remap(
            out, sample_map, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        out = cv2.addWeighted(out, 0.5, shifted, 0.5, 0.0)
    return out
