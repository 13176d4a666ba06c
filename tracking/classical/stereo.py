"""Sparse stereo matching on a rectified pair: ZNCC along the epipolar row with shiftable
windows, LK sub-pixel refinement, and a left-right consistency check."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from tracking.classical.patches import parabola_peak, row_zncc, to_grey
from tracking.interfaces import StereoResult, check_pair, check_points

WindowMode = Literal["centred", "fallback", "best"]


def window_offsets(radius: int, shifted: bool) -> np.ndarray:
    """Patch-centre offsets to try: the centred window, plus four corner-shifted ones.

    A point next to a depth edge is matched by whichever window lies on its own surface.
    """
    if not shifted:
        return np.zeros((1, 2))
    s = float(radius)
    return np.array([[0.0, 0.0], [-s, -s], [s, -s], [-s, s], [s, s]])


@dataclass
class _Peak:
    x: float
    score: float
    offset: np.ndarray
    interior: bool


@dataclass
class EpipolarMatcher:
    """Finds each left point in the right image of a rectified pair (a `StereoMatcher`).

    The right point lies on the same row at x - d, d in [min_disparity_px, max_disparity_px]
    (None: as far as the image edge). `score` is the ZNCC peak; `valid` means a peak inside the
    range, a textured patch, and agreement of the right-to-left search within `lr_tolerance_px`.
    `windows`: "centred" uses the window centred on the point; "best" the best of it and four
    corner-shifted ones (robust at depth edges and next to saturated or flat areas, 5x the cost);
    "fallback" tries the centred one first and the shifted ones only where it fails.
    """

    patch_radius: int = 12
    min_disparity_px: float = 0.0
    max_disparity_px: float | None = None
    windows: WindowMode = "fallback"
    lr_tolerance_px: float = 1.0
    min_score: float = 0.6
    refine_lk: bool = True
    max_refine_shift_px: float = 1.0
    min_patch_std: float = 1.0

    def match(self, left: np.ndarray, right: np.ndarray, points_xy: np.ndarray) -> StereoResult:
        """Match `points_xy` (left rectified pixels) into the right image."""
        n = len(np.asarray(points_xy).reshape(-1, 2))
        hi = np.inf if self.max_disparity_px is None else self.max_disparity_px
        return self.match_in_range(
            left, right, points_xy, np.full(n, self.min_disparity_px), np.full(n, hi)
        )

    def match_in_range(
        self,
        left: np.ndarray,
        right: np.ndarray,
        points_xy: np.ndarray,
        min_disparity_px: np.ndarray,
        max_disparity_px: np.ndarray,
    ) -> StereoResult:
        """`match` with a disparity interval per point (a prior from the previous frame)."""
        check_pair(left, right)
        pts = check_points(points_xy, left.shape, "left points")
        d_min = np.broadcast_to(np.asarray(min_disparity_px, dtype=np.float64), len(pts))
        d_max = np.broadcast_to(np.asarray(max_disparity_px, dtype=np.float64), len(pts))
        left8, right8 = to_grey(left), to_grey(right)
        left32, right32 = left8.astype(np.float32), right8.astype(np.float32)
        images = (left8, right8, left32, right32)
        n = len(pts)
        out = np.full((n, 2), np.nan)
        score = np.zeros(n)
        valid = np.zeros(n, dtype=bool)
        first = "best" if self.windows == "best" else "centred"
        todo = np.arange(n)
        for mode in (first, "best") if self.windows == "fallback" else (first,):
            o, sc, v = self._match(images, pts[todo], d_min[todo], d_max[todo], mode == "best")
            out[todo], score[todo], valid[todo] = o, sc, v
            todo = todo[~v]
            if len(todo) == 0:
                break
        return StereoResult(points_right_xy=out, score=score, valid=valid)

    def _match(
        self,
        images: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        pts: np.ndarray,
        d_min: np.ndarray,
        d_max: np.ndarray,
        shifted: bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One pass of search, refinement and left-right check with one set of windows."""
        left8, right8, left32, right32 = images
        width = left8.shape[1]
        offsets = window_offsets(self.patch_radius, shifted)
        n = len(pts)
        out = np.full((n, 2), np.nan)
        score = np.zeros(n)
        valid = np.zeros(n, dtype=bool)
        used = np.zeros((n, 2))
        for i, (x, y) in enumerate(pts):
            d_hi = min(d_max[i], x)
            peak = self._search(left32, right32, x, y, x - d_hi, d_hi - d_min[i], offsets)
            if peak is None:
                continue
            out[i] = (peak.x, y)
            score[i] = peak.score
            used[i] = peak.offset
            valid[i] = peak.score >= self.min_score and peak.interior
        if self.refine_lk and np.any(valid):
            out[valid] = self._refine(left8, right8, pts[valid], out[valid], used[valid])
        for i in np.flatnonzero(valid):
            d_hi = min(d_max[i], width - 1 - out[i, 0])
            x_lo = out[i, 0] + d_min[i]
            back = self._search(
                right32, left32, out[i, 0], out[i, 1], x_lo, d_hi - d_min[i], offsets
            )
            valid[i] = back is not None and abs(back.x - pts[i, 0]) <= self.lr_tolerance_px
        return out, score, valid

    def _search(
        self,
        src32: np.ndarray,
        dst32: np.ndarray,
        x: float,
        y: float,
        x_lo: float,
        span: float,
        offsets: np.ndarray,
    ) -> _Peak | None:
        """Best ZNCC peak for the patch at (x, y) of `src32` among dst columns x_lo..x_lo+span."""
        if span < 0:
            return None
        r = self.patch_radius
        size = 2 * r + 1
        n_steps = int(np.floor(span)) + 1
        best: _Peak | None = None
        for ox, oy in offsets:
            tpl = cv2.getRectSubPix(src32, (size, size), (float(x + ox), float(y + oy)))
            if float(tpl.std()) < self.min_patch_std:
                continue
            scores = row_zncc(src32, dst32, x + ox, y + oy, x_lo + ox, n_steps, r)
            k = int(np.argmax(scores))
            if best is None or scores[k] > best.score:
                best = _Peak(
                    x=x_lo + k + parabola_peak(scores, k),
                    score=float(scores[k]),
                    offset=np.array([ox, oy]),
                    interior=0 < k < n_steps - 1 or n_steps == 1,
                )
        return best

    def _refine(
        self,
        left8: np.ndarray,
        right8: np.ndarray,
        pts: np.ndarray,
        guess: np.ndarray,
        offsets: np.ndarray,
    ) -> np.ndarray:
        """Sub-pixel LK refinement of the winning window, kept only near the ZNCC peak."""
        size = 2 * self.patch_radius + 1
        p0 = (pts + offsets).astype(np.float32).reshape(-1, 1, 2)
        p1 = (guess + offsets).astype(np.float32).reshape(-1, 1, 2).copy()
        p1, status, _ = cv2.calcOpticalFlowPyrLK(
            left8, right8, p0, p1, winSize=(size, size), maxLevel=0,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01),
        )  # fmt: skip
        p1 = p1.reshape(-1, 2).astype(np.float64) - offsets
        ok = status.reshape(-1).astype(bool) & (
            np.linalg.norm(p1 - guess, axis=1) <= self.max_refine_shift_px
        )
        return np.where(ok[:, None], p1, guess)
