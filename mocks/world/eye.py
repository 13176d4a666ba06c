"""One simulated camera: its rays on a coarse pixel grid, projection, and the coarse-to-full upsampling.

Geometry is evaluated exactly on a grid every `STEP_PX` pixels (rays through the distorted lens) and
interpolated bilinearly to full resolution. Lens and plate pose vary slowly; the relief sets the step:
at 8 px the map is within 0.05 px (tissue, 99th percentile) and 0.15 px (print ridges) of a 4 px grid.
"""

from __future__ import annotations

import cv2
import numpy as np

STEP_PX = 8


def undistort_normalized(pix: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Raw pixels (N, 2) -> ideal normalized image coordinates (N, 2), inverting OpenCV's model.

    Newton iterations on the forward model give ~1e-12 accuracy, unlike cv2.undistortPoints' fixed
    five fixed-point steps.
    """
    k1, k2, p1, p2 = D[:4]
    k3 = D[4] if len(D) > 4 else 0.0
    xd = (pix[:, 0] - K[0, 2] - K[0, 1] * (pix[:, 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
    yd = (pix[:, 1] - K[1, 2]) / K[1, 1]
    x, y = xd.copy(), yd.copy()
    for _ in range(20):
        r2 = x * x + y * y
        rad = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        drad = k1 + 2 * k2 * r2 + 3 * k3 * r2**2  # d rad / d r2
        fx = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
        fy = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
        jxx = rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
        jxy = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
        jyx = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
        jyy = rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
        det = jxx * jyy - jxy * jyx
        x = x - (jyy * fx - jxy * fy) / det
        y = y - (-jyx * fx + jxx * fy) / det
    return np.column_stack([x, y])


class Eye:
    """A camera of the stereo pair, with rays expressed in the left (reference) camera frame.

    The coarse grid has points at pixel x = STEP_PX * i + (STEP_PX - 1) / 2 for i = -1 .. W/STEP_PX
    (one extra cell each side), so cv2.resize's bilinear upsampling of a coarse array lands exactly on
    the full-resolution pixels after cropping one cell. Per-grid arrays keep the grid's 2D shape, so
    they can be sampled with cv2.remap and upsampled without reshaping.
    """

    def __init__(
        self, K: np.ndarray, D: np.ndarray, R: np.ndarray, T: np.ndarray, size: tuple[int, int]
    ):
        self.K, self.D = K, D
        self.R = np.asarray(R, dtype=float)
        self.tvec = np.asarray(T, dtype=float).ravel()
        self.size = size
        w, h = size
        half = (STEP_PX - 1) / 2
        xs = STEP_PX * np.arange(-1, w // STEP_PX + 1) + half
        ys = STEP_PX * np.arange(-1, -(-h // STEP_PX) + 1) + half
        self.grid_shape = (len(ys), len(xs))
        gx, gy = np.meshgrid(xs, ys)
        self.grid_px = np.dstack([gx, gy])  # (gh, gw, 2) pixel coordinates of the grid points
        norm = undistort_normalized(self.grid_px.reshape(-1, 2), K, D)
        rays_eye = np.column_stack([norm, np.ones(len(norm))])
        # X_eye = R X_ref + T  =>  rays in the reference frame are R^T d, from centre -R^T T.
        self.rays = (rays_eye @ self.R).astype(np.float32).reshape(*self.grid_shape, 3)
        self.centre = -self.R.T @ self.tvec
        r = np.hypot((gx - K[0, 2]) / (w / 2), (gy - K[1, 2]) / (h / 2)) / np.sqrt(2)
        self.radius = r.astype(np.float32)  # 0 at the principal point, ~1 in the corners

    def upsample(self, coarse: np.ndarray) -> np.ndarray:
        """Bilinear interpolation of a coarse-grid array (grid shape [, C]) to full resolution."""
        gh, gw = self.grid_shape
        big = cv2.resize(coarse, (gw * STEP_PX, gh * STEP_PX), interpolation=cv2.INTER_LINEAR)
        w, h = self.size
        return big[STEP_PX : STEP_PX + h, STEP_PX : STEP_PX + w]

    def project(self, points_ref: np.ndarray) -> np.ndarray:
        """Reference-frame 3D points (N, 3) -> raw pixel coordinates (N, 2), OpenCV's lens model."""
        p = points_ref @ self.R.T + self.tvec
        x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
        k1, k2, p1, p2 = self.D[:4]
        k3 = self.D[4] if len(self.D) > 4 else 0.0
        r2 = x * x + y * y
        rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        K = self.K
        return np.column_stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]])
