"""Semi-global matching at sparse points: census costs along rays that end at each point,
aggregated with SGM penalties; the point's own aggregated cost curve picks its disparity.

SGM's path cost at a pixel depends only on the pixels before it on that path, so the full
dense SGM result at a point is reproduced (up to the path length) by the rays ending there:
a few hundred pixels per point instead of the whole image.
"""

from __future__ import annotations

import cv2
import numpy as np

# Path directions (dx, dy): the 8 neighbours, then the 8 knight moves between them.
RAY_DIRECTIONS = np.array(
    [[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [-1, -1], [1, -1], [-1, 1],
     [2, 1], [-2, -1], [2, -1], [-2, 1], [1, 2], [-1, -2], [1, -2], [-1, 2]]
)  # fmt: skip
OUTSIDE_COST = 1e3  # cost of a disparity outside a point's range or the image


def census(grey: np.ndarray, radius: int) -> np.ndarray:
    """Census transform with a (2r+1)^2 window (r <= 3): one bit per neighbour darker than
    the centre, as uint64 codes. Robust to the gain and offset differences of two cameras."""
    if not 1 <= radius <= 3:
        raise ValueError(f"census radius must be 1..3, got {radius}")
    h, w = grey.shape
    padded = cv2.copyMakeBorder(grey, radius, radius, radius, radius, cv2.BORDER_REPLICATE)
    code = np.zeros((h, w), np.uint64)
    one = np.uint64(1)
    for dy in range(2 * radius + 1):
        for dx in range(2 * radius + 1):
            if dy == radius and dx == radius:
                continue
            bit = (padded[dy : dy + h, dx : dx + w] < grey).astype(np.uint64)
            code = (code << one) | bit
    return code


def _rays(
    px: np.ndarray, py: np.ndarray, n_dirs: int, length: int, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, n_dirs, length + 1) of the rays ending at each point, far end
    first, clipped to the image."""
    dirs = RAY_DIRECTIONS[:n_dirs]
    back = np.arange(length, -1, -1)
    xs = px[:, None, None] - dirs[None, :, None, 0] * back[None, None, :]
    ys = py[:, None, None] - dirs[None, :, None, 1] * back[None, None, :]
    return np.clip(xs, 0, shape[1] - 1), np.clip(ys, 0, shape[0] - 1)


def ray_costs(
    codes_src: np.ndarray,
    codes_dst: np.ndarray,
    px: np.ndarray,
    py: np.ndarray,
    d_lo: np.ndarray,
    d_hi: np.ndarray,
    n_disp: int,
    n_dirs: int,
    length: int,
    sign: int,
) -> np.ndarray:
    """Census Hamming costs (N, n_dirs, length + 1, n_disp) of the ray pixels at disparities
    d_lo + k; the match of src pixel x is dst pixel x - sign * d. Disparities above d_hi or
    leading outside the image cost OUTSIDE_COST."""
    xs, ys = _rays(px, py, n_dirs, length, codes_src.shape)
    d = d_lo[:, None, None, None] + np.arange(n_disp)[None, None, None, :]
    x_dst = xs[..., None] - sign * d
    width = codes_src.shape[1]
    ok = (x_dst >= 0) & (x_dst <= width - 1) & (d <= d_hi[:, None, None, None])
    dst = codes_dst[ys[..., None], np.clip(x_dst, 0, width - 1)]
    cost = np.bitwise_count(codes_src[ys, xs][..., None] ^ dst).astype(np.float32)
    return np.where(ok, cost, np.float32(OUTSIDE_COST))


def ray_intensity_steps(
    grey: np.ndarray, px: np.ndarray, py: np.ndarray, n_dirs: int, length: int
) -> np.ndarray:
    """|I(step) - I(step before)| along each ray (N, n_dirs, length): where SGM lets the
    disparity jump more cheaply (depth edges usually are intensity edges)."""
    xs, ys = _rays(px, py, n_dirs, length, grey.shape)
    values = grey[ys, xs].astype(np.float32)
    return np.abs(np.diff(values, axis=2))


def aggregate_rays(
    cost: np.ndarray, steps: np.ndarray, p1: float, p2: float, p2_gamma: float
) -> np.ndarray:
    """Sum over the rays of the SGM path cost at each ray's end: (N, n_disp).

    A disparity change of 1 costs p1, a larger one p2 / (1 + |dI| / p2_gamma) (at least p1)."""
    path = cost[:, :, 0]
    for k in range(1, cost.shape[2]):
        best = path.min(axis=2, keepdims=True)
        jump = np.maximum(p1, p2 / (1.0 + steps[:, :, k - 1] / p2_gamma))[..., None]
        near = np.minimum(path[..., :-1], path[..., 1:]) + p1
        step = path.copy()
        step[..., 1:] = np.minimum(step[..., 1:], near)
        step[..., :-1] = np.minimum(step[..., :-1], near)
        path = cost[:, :, k] + np.minimum(step, best + jump) - best
    return path.sum(axis=1)
