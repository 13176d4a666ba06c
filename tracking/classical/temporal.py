"""Temporal point tracking: pyramidal Lucas-Kanade frame to frame, a forward-backward check,
and a refinement against the first frame's appearance so that drift does not accumulate."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from tracking.classical.patches import to_grey
from tracking.interfaces import TrackResult, check_points

_LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)


def normalise_local(grey: np.ndarray, radius: int) -> np.ndarray:
    """Locally zero-mean, unit-contrast version of an image as uint8 (gain/bias invariant),
    so the anchor template still fits after brightness changes with distance to the light."""
    img = grey.astype(np.float32)
    k = (2 * radius + 1, 2 * radius + 1)
    mean = cv2.boxFilter(img, -1, k)
    var = cv2.boxFilter(img * img, -1, k) - mean * mean
    out = (img - mean) / np.sqrt(np.maximum(var, 4.0))
    return np.clip(out * 40.0 + 128.0, 0, 255).astype(np.uint8)


@dataclass
class _Roi:
    x0: int
    y0: int
    x1: int
    y1: int

    @classmethod
    def around(cls, pts: np.ndarray, margin: int, shape: tuple[int, ...]) -> _Roi:
        h, w = shape[:2]
        lo = np.floor(pts.min(axis=0)).astype(int) - margin
        hi = np.ceil(pts.max(axis=0)).astype(int) + margin + 1
        return cls(max(lo[0], 0), max(lo[1], 0), min(hi[0], w), min(hi[1], h))

    def crop(self, image: np.ndarray) -> np.ndarray:
        return image[self.y0 : self.y1, self.x0 : self.x1]

    @property
    def origin(self) -> np.ndarray:
        return np.array([self.x0, self.y0], dtype=np.float64)


@dataclass
class LKTracker:
    """Frame-by-frame tracker (a `PointTracker` with no latency).

    Points failing the forward-backward check (> `fb_threshold_px`) are reported invisible and
    re-acquired from the first-frame template when it fits again. With `anchor`, each point is
    re-aligned to its first-frame patch (locally normalised) when that lands within
    `anchor_max_shift_px` of the frame-to-frame estimate.
    """

    win_size: int = 21
    max_level: int = 3
    fb_threshold_px: float = 1.0
    anchor: bool = True
    anchor_win_size: int = 31
    anchor_max_shift_px: float = 2.0
    latency_frames: int = 0
    _template: np.ndarray | None = field(default=None, repr=False)
    _template_pts: np.ndarray | None = field(default=None, repr=False)
    _prev: np.ndarray | None = field(default=None, repr=False)
    _pts: np.ndarray | None = field(default=None, repr=False)
    _index: int = field(default=0, repr=False)

    def initialize(self, frame: np.ndarray, points_xy: np.ndarray) -> TrackResult:
        """Start tracking `points_xy` (pixels of `frame`)."""
        pts = check_points(points_xy, frame.shape, "query points")
        grey = to_grey(frame)
        self._template = grey.copy()
        self._template_pts = pts.copy()
        self._prev = self._template
        self._pts = pts.copy()
        self._index = 0
        n = len(pts)
        return TrackResult(0, pts.copy(), np.ones(n, dtype=bool), np.ones(n))

    def update(self, frame: np.ndarray) -> list[TrackResult]:
        """Track into the next frame; returns exactly one result."""
        if self._prev is None or self._pts is None:
            raise RuntimeError("LKTracker.update called before initialize")
        if frame.shape[:2] != self._prev.shape[:2]:
            raise ValueError(
                f"frame size {frame.shape[1]}x{frame.shape[0]} differs from the first frame's "
                f"{self._prev.shape[1]}x{self._prev.shape[0]}"
            )
        grey = to_grey(frame)
        self._index += 1
        reach = self.win_size * (2**self.max_level)
        roi = _Roi.around(self._pts, reach, grey.shape)
        prev, cur = roi.crop(self._prev), roi.crop(grey)
        p0 = self._pts - roi.origin
        p1, ok, fb_err = self._forward_backward(prev, cur, p0)
        new = np.where(ok[:, None], p1 + roi.origin, self._pts)
        score = np.where(ok, np.exp(-fb_err), 0.0)
        if self.anchor:
            new, anchored = self._anchor(grey, new, ok)
            ok = ok | anchored
            score = np.where(anchored & (score == 0), 0.5, score)
        h, w = grey.shape[:2]
        inside = (new[:, 0] >= 0) & (new[:, 0] <= w - 1) & (new[:, 1] >= 0) & (new[:, 1] <= h - 1)
        self._pts = np.where(inside[:, None], new, self._pts)
        self._prev = grey
        visible = ok & inside
        return [TrackResult(self._index, self._pts.copy(), visible, np.where(visible, score, 0.0))]

    def flush(self) -> list[TrackResult]:
        """Nothing is ever pending."""
        return []

    def _lk(
        self,
        a: np.ndarray,
        b: np.ndarray,
        p0: np.ndarray,
        guess: np.ndarray | None,
        win: int,
        level: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        flags = 0
        p1 = None
        if guess is not None:
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
            p1 = guess.astype(np.float32).reshape(-1, 1, 2).copy()
        out, status, _ = cv2.calcOpticalFlowPyrLK(
            a, b, p0.astype(np.float32).reshape(-1, 1, 2), p1, winSize=(win, win),
            maxLevel=level, criteria=_LK_CRITERIA, flags=flags,
        )  # fmt: skip
        return out.reshape(-1, 2).astype(np.float64), status.reshape(-1).astype(bool)

    def _forward_backward(
        self, prev: np.ndarray, cur: np.ndarray, p0: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p1, st1 = self._lk(prev, cur, p0, None, self.win_size, self.max_level)
        back, st2 = self._lk(cur, prev, p1, p0, self.win_size, self.max_level)
        fb_err = np.linalg.norm(back - p0, axis=1)
        return p1, st1 & st2 & (fb_err <= self.fb_threshold_px), fb_err

    def _anchor(
        self, grey: np.ndarray, pts: np.ndarray, ok: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Re-align each point to its first-frame patch; returns points and where that held."""
        assert self._template is not None and self._template_pts is not None
        win = self.anchor_win_size
        margin = 2 * win
        extent = np.maximum(np.ptp(self._template_pts, axis=0), np.ptp(pts, axis=0))
        size = tuple(int(v) for v in np.ceil(extent) + 2 * margin + 1)
        t_origin, tpl = _crop(self._template, self._template_pts, size)
        c_origin, cur = _crop(grey, pts, size)
        radius = win // 4
        p1, status = self._lk(
            normalise_local(tpl, radius), normalise_local(cur, radius),
            self._template_pts - t_origin, pts - c_origin, win, 1,
        )  # fmt: skip
        p1 = p1 + c_origin
        shift = np.linalg.norm(p1 - pts, axis=1)
        limit = np.where(ok, self.anchor_max_shift_px, 2.0 * self.anchor_max_shift_px)
        held = status & (shift <= limit)
        return np.where(held[:, None], p1, pts), held


def _crop(
    image: np.ndarray, pts: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """A (width, height) = `size` crop centred on the points' box, borders replicated."""
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    origin = np.floor(centre - 0.5 * (np.array(size) - 1))
    crop = cv2.getRectSubPix(
        image, size, tuple(float(v) for v in origin + 0.5 * (np.array(size) - 1))
    )
    return origin, crop
