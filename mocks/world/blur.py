"""Motion blur as the time average over the exposure, built by repeated halving.

The frame rendered at the first sub-exposure instant is averaged with itself displaced by the image
motion f(x) over the exposure: pass k averages J(x) and J(x - f(x) / 2^k), so K passes average 2^K
evenly spaced instants, the sub-exposure average a camera integrates, at log2 of its cost. f comes
from the real motion (surface points projected at the exposure's start and end) and is fitted by an
affine field, which holds translation, zoom (motion along the optical axis) and roll of the plate,
so each pass is one fast cv2.warpAffine. Relief makes the true field deviate from affine by only
relief/distance (~2 %) of the blur length.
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


def fit_affine_flow(points_px: np.ndarray, flow_px: np.ndarray) -> np.ndarray:
    """Least-squares 2x3 A with flow ~= A @ (x, y, 1) over the given points."""
    X = np.column_stack([points_px, np.ones(len(points_px))])
    A, *_ = np.linalg.lstsq(X, flow_px, rcond=None)
    return A.T


def motion_blur(image: np.ndarray, flow_affine: np.ndarray, passes: int) -> np.ndarray:
    """Average `image` (the first instant) along the affine motion field with `passes` halvings."""
    h, w = image.shape[:2]
    out = image
    for k in range(1, passes + 1):
        s = 1.0 / (1 << k)
        M = np.eye(2, 3) - s * flow_affine  # destination x samples the source at x - s f(x)
        shifted = cv2.warpAffine(
            out, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )  # fmt: skip
        out = cv2.addWeighted(out, 0.5, shifted, 0.5, 0.0)
    return out
