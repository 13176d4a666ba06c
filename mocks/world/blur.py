"""Motion blur as the time average over the exposure: affine halving passes, then a short line fill.

The frame rendered at the first sub-exposure instant is averaged with itself displaced by the image
motion f(x) over the exposure: pass k averages J(x) and J(x - f(x) / 2^k), so K passes average 2^K
evenly spaced instants, at log2 of their cost. f comes from the real motion (surface points
projected at the exposure's start and end) fitted by an affine field, which holds translation, zoom
(motion along the optical axis) and roll of the plate, so each pass is one cv2.warpAffine; relief
makes the true field deviate from affine by only relief/distance (~2 %) of the blur length.
The passes stop once neighbouring instants are at most FILL_MAX_PX apart; one cv2.filter2D with a
segment of that spacing along the motion at the image centre then joins them into the continuous
average (a pass costs about as much as a short fill, so the fill replaces the last two or three
passes). Only the fill ignores how the field varies over the image, so there are enough passes to
keep that variation (zoom, roll) between neighbouring instants under FILL_VARIATION_PX.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

MIN_BLUR_PX = 0.75  # motion shorter than this adds nothing visible
FILL_MAX_PX = 5.0  # longest spacing of the instants that the line fill joins
FILL_VARIATION_PX = 1.5  # most the fill may differ from the local spacing of the instants
MAX_PASSES = 7


def passes_for(flow_affine: np.ndarray, max_motion_px: float, size: tuple[int, int]) -> int:
    """Halving passes needed so that the line fill stays short and nearly uniform.

    Neighbouring instants end at most FILL_MAX_PX apart, and the field's variation between the image
    centre and its corners, divided by 2^passes, at most FILL_VARIATION_PX.
    """
    w, h = size
    corners = np.array([[-w, -h], [w, -h], [-w, h], [w, h]], dtype=float) / 2
    variation = float(np.max(np.linalg.norm(corners @ flow_affine[:, :2].T, axis=1)))
    need = max(max_motion_px / FILL_MAX_PX, variation / FILL_VARIATION_PX)
    return 0 if need <= 1 else min(MAX_PASSES, math.ceil(math.log2(need)))


def first_instant(passes: int) -> float:
    """Exposure fraction (0..1) of the first of the 2^passes instants, centred in its slot."""
    return 0.5 / (1 << passes)


def fit_affine_flow(points_px: np.ndarray, flow_px: np.ndarray) -> np.ndarray:
    """Least-squares 2x3 A with flow ~= A @ (x, y, 1) over the given points."""
    X = np.column_stack([points_px, np.ones(len(points_px))])
    A, *_ = np.linalg.lstsq(X, flow_px, rcond=None)
    return A.T


def line_kernel(span_px: np.ndarray) -> np.ndarray:
    """filter2D kernel averaging a centred segment `span_px` (dx, dy) long.

    Each pixel along the segment's major axis gets the length of segment it covers, split linearly
    between the two nearest pixels across: about two taps per pixel of length, and filter2D's cost
    grows with the number of non-zero taps.
    """
    span = np.asarray(span_px, dtype=float)
    major = 0 if abs(span[0]) >= abs(span[1]) else 1
    length = abs(span[major])
    slope = span[1 - major] / span[major] if length > 0 else 0.0
    r = math.ceil(length / 2 + 0.5)
    j = np.arange(-r, r + 1, dtype=float)
    lo, hi = np.maximum(j - 0.5, -length / 2), np.minimum(j + 0.5, length / 2)
    cover = np.clip(hi - lo, 0, None) if length > 0 else (j == 0).astype(float)
    across = slope * np.clip((lo + hi) / 2, -length / 2, length / 2)
    i0 = np.floor(across).astype(int)
    f = across - i0
    kernel = np.zeros((2 * r + 1, 2 * r + 1))
    jj = np.arange(2 * r + 1)
    np.add.at(kernel, (i0 + r, jj), cover * (1 - f))
    np.add.at(kernel, (i0 + 1 + r, jj), cover * f)
    if major == 1:  # built with rows across and columns along the segment
        kernel = kernel.T
    rows, cols = np.nonzero(kernel > 1e-9)
    e = int(max(np.max(np.abs(rows - r)), np.max(np.abs(cols - r))))
    kernel = kernel[r - e : r + e + 1, r - e : r + e + 1]
    return (kernel / kernel.sum()).astype(np.float32)


def motion_blur(
    image: np.ndarray, flow_affine: np.ndarray, passes: int, centre_px: np.ndarray
) -> np.ndarray:
    """Average `image` (the first instant) over the motion: `passes` halvings, then the line fill."""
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
    kernel = line_kernel(flow_affine @ np.array([centre_px[0], centre_px[1], 1.0]) / (1 << passes))
    if kernel.size > 1:  # a fill shorter than a pixel rasterises to the identity
        out = cv2.filter2D(out, -1, kernel, borderType=cv2.BORDER_REPLICATE)
    return out
