"""Synthetic stereo rigs and rendered checkerboard views for the calibration tests."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lab.calibration.board import Board
from protocol.calibration import StereoCalibration
from protocol.pose import rotvec_to_matrix


def make_calibration(
    size: tuple[int, int] = (960, 540),
    focal_px: float = 900.0,
    baseline_mm: float = 5.0,
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0),
) -> StereoCalibration:
    """A laparoscope-like pair: left at the origin, right `baseline_mm` along +x, slightly toed in."""
    w, h = size
    K = np.array([[focal_px, 0, w / 2 - 3.5], [0, focal_px * 1.001, h / 2 + 2.0], [0, 0, 1]])
    K2 = K.copy()
    K2[0, 0] *= 1.002
    K2[0, 2] += 4.0
    R = rotvec_to_matrix(np.array([0.002, -0.01, 0.001]))
    T = -R @ np.array([baseline_mm, 0.05, 0.02])
    return StereoCalibration(
        K1=K, D1=list(distortion), K2=K2, D2=list(distortion), R=R, T=T, image_size=size
    )


@dataclass
class Renderer:
    """Draws a chessboard seen by both cameras of a calibration (anti-aliased, optional noise)."""

    calibration: StereoCalibration
    board: Board
    px_per_mm: float = 12.0
    margin_squares: float = 1.0

    def __post_init__(self) -> None:
        b = self.board
        sq = b.square_mm
        w_mm = (b.cols + 1 + 2 * self.margin_squares) * sq
        h_mm = (b.rows + 1 + 2 * self.margin_squares) * sq
        s = self.px_per_mm
        tex = np.full((round(h_mm * s), round(w_mm * s)), 255, np.uint8)
        m = self.margin_squares * sq
        for r in range(b.rows + 1):
            for c in range(b.cols + 1):
                if (r + c) % 2 == 0:
                    x0, y0 = round((m + c * sq) * s), round((m + r * sq) * s)
                    tex[y0 : round((m + (r + 1) * sq) * s), x0 : round((m + (c + 1) * sq) * s)] = 0
        self.texture = tex
        # texture px (centres at integers) -> board mm (origin at the first inner corner)
        off = 0.5 / s - (m + sq)
        self.tex_to_board = np.array([[1 / s, 0, off], [0, 1 / s, off], [0, 0, 1.0]])

    def _view(self, K: np.ndarray, D: np.ndarray, R_cb: np.ndarray, t_cb: np.ndarray) -> np.ndarray:
        w, h = self.calibration.image_size
        ss = 2
        Ks = K.copy()
        Ks[:2] *= ss
        Ks[0, 2] += (ss - 1) / 2
        Ks[1, 2] += (ss - 1) / 2
        H = Ks @ np.column_stack([R_cb[:, 0], R_cb[:, 1], t_cb]) @ self.tex_to_board
        big = cv2.warpPerspective(
            self.texture, H, (w * ss, h * ss), flags=cv2.INTER_LINEAR, borderValue=128
        )
        img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
        if np.any(np.asarray(D) != 0):
            ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
            pts = np.column_stack([xs.ravel(), ys.ravel()]).reshape(-1, 1, 2)
            und = cv2.undistortPoints(pts, K, D, P=K).reshape(h, w, 2)
            img = cv2.remap(img, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderValue=128)
        return img

    def render(
        self,
        R_cam_board: np.ndarray,
        t_cam_board_mm: np.ndarray,
        noise: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Left and right BGR images of the board at this pose in the left camera frame."""
        a = self.calibration.arrays()
        R, T = a["R"], a["T"]
        views = [
            self._view(a["K1"], a["D1"], R_cam_board, t_cam_board_mm),
            self._view(a["K2"], a["D2"], R @ R_cam_board, R @ t_cam_board_mm + T),
        ]
        out = []
        for v in views:
            f = v.astype(np.float32)
            if noise > 0:
                f += (rng or np.random.default_rng(0)).normal(0, noise, f.shape).astype(np.float32)
            out.append(cv2.cvtColor(np.clip(f, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR))
        return out[0], out[1]


def board_pose(
    board: Board, centre_cam_mm: np.ndarray, rotvec: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) placing the board's corner centroid at `centre_cam_mm` with the given tilt."""
    R = rotvec_to_matrix(np.asarray(rotvec, dtype=float))
    t = np.asarray(centre_cam_mm, dtype=float) - R @ board.centre_mm()
    return R, t
