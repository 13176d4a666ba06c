"""Temporal point tracking: pyramidal Lucas-Kanade frame to frame, a forward-backward check,
and a refinement against the first frame's appearance so that drift does not accumulate."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from tracking.classical.patches import parabola_peak, to_grey
from tracking.interfaces import TrackResult, check_points

_LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)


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

    LK starts each point at its position moved by its last frame-to-frame step, so fast motion
    (tens of pixels a frame) leaves only the change of velocity for the pyramid to find.
    Points failing the forward-backward check (> `fb_threshold_px`) are reported invisible and
    re-acquired from the first-frame template when it fits again. With `anchor`, each point is
    re-found each frame by its first-frame patch (ZNCC) within `anchor_search_px` of the
    frame-to-frame estimate, so the track is tied to the first frame and does not drift.
    """

    win_size: int = 21
    max_level: int = 3
    fb_threshold_px: float = 1.0
    anchor: bool = True
    anchor_refine_px: int = 3
    anchor_near_px: int = 6
    anchor_points_per_frame: int = 36
    anchor_search_px: int = 32
    anchor_patch_px: int = 48
    min_anchor_score: float = 0.5
    latency_frames: int = 0
    _patches: np.ndarray | None = field(default=None, repr=False)
    _half_patches: np.ndarray | None = field(default=None, repr=False)
    _prev: np.ndarray | None = field(default=None, repr=False)
    _pts: np.ndarray | None = field(default=None, repr=False)
    _velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    _index: int = field(default=0, repr=False)

    def initialize(self, frame: np.ndarray, points_xy: np.ndarray) -> TrackResult:
        """Start tracking `points_xy` (pixels of `frame`)."""
        pts = check_points(points_xy, frame.shape, "query points")
        grey = to_grey(frame)
        s = self.anchor_patch_px | 1
        half = cv2.pyrDown(grey)
        hs = (self.anchor_patch_px // 2) | 1
        self._patches = np.stack(
            [cv2.getRectSubPix(grey, (s, s), (float(x), float(y))) for x, y in pts]
        )
        self._half_patches = np.stack(
            [cv2.getRectSubPix(half, (hs, hs), (float(x) / 2, float(y) / 2)) for x, y in pts]
        )
        self._prev = grey.copy()
        self._pts = pts.copy()
        self._velocity = np.zeros_like(pts)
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
        pred = self._pts + self._velocity
        reach = self.win_size * (2**self.max_level)
        roi = _Roi.around(np.vstack([self._pts, pred]), reach, grey.shape)
        prev, cur = roi.crop(self._prev), roi.crop(grey)
        p0 = self._pts - roi.origin
        p1, ok, fb_err = self._forward_backward(prev, cur, p0, pred - roi.origin)
        new = np.where(ok[:, None], p1 + roi.origin, self._predict_lost(pred, p1 + roi.origin, ok))
        score = np.where(ok, np.exp(-fb_err), 0.0)
        if self.anchor:
            new, anchored = self._anchor(grey, new, ok)
            score = np.where(anchored & ~ok, 0.5, score)
            ok = ok | anchored
        h, w = grey.shape[:2]
        inside = (new[:, 0] >= 0) & (new[:, 0] <= w - 1) & (new[:, 1] >= 0) & (new[:, 1] <= h - 1)
        new = np.where(inside[:, None], new, self._pts)
        step = new - self._pts
        if np.any(ok & inside):
            step = np.where((ok & inside)[:, None], step, np.median(step[ok & inside], axis=0))
        self._velocity = step
        self._pts = new
        self._prev = grey
        visible = ok & inside
        return [TrackResult(self._index, self._pts.copy(), visible, np.where(visible, score, 0.0))]

    def _predict_lost(self, pred: np.ndarray, tracked: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """Positions for points LK lost: carried by the similarity motion of the tracked ones."""
        if np.count_nonzero(ok) < 3:
            return pred
        M, _ = cv2.estimateAffinePartial2D(
            self._pts[ok].astype(np.float32), tracked[ok].astype(np.float32)
        )
        if M is None:
            return pred
        return self._pts @ M[:, :2].T + M[:, 2]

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
        self, prev: np.ndarray, cur: np.ndarray, p0: np.ndarray, guess: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p1, st1 = self._lk(prev, cur, p0, guess, self.win_size, self.max_level)
        back, st2 = self._lk(cur, prev, p1, p0, self.win_size, self.max_level)
        fb_err = np.linalg.norm(back - p0, axis=1)
        return p1, st1 & st2 & (fb_err <= self.fb_threshold_px), fb_err

    def _anchor(
        self, grey: np.ndarray, pts: np.ndarray, ok: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Re-find each point's first-frame patch near its estimate: sub-pixel ZNCC within
        `anchor_near_px` where LK held, else (or when that fails) a coarse ZNCC search at half
        resolution over `anchor_search_px` first. ZNCC ignores gain and offset, so shading
        changes with distance do not bias it. With many points, those LK holds are re-found in
        turns of at most `anchor_points_per_frame`."""
        out = pts.copy()
        held = np.zeros(len(pts), dtype=bool)
        stride = -(-len(pts) // self.anchor_points_per_frame)
        due = ~ok | (np.arange(len(pts)) % stride == self._index % stride)
        near = np.flatnonzero(ok & due)
        out[near], held[near] = self._fine(grey, pts[near], near, self.anchor_near_px)
        far = np.flatnonzero(due & ~held)
        if len(far):
            coarse, zncc = self._relocate(grey, pts[far], far)
            fine, fine_ok = self._fine(grey, coarse, far, self.anchor_refine_px)
            fine_ok &= zncc >= self.min_anchor_score
            out[far[fine_ok]] = fine[fine_ok]
            held[far] = fine_ok
        return np.where(held[:, None], out, pts), held

    def _fine(
        self, grey: np.ndarray, pts: np.ndarray, idx: np.ndarray, radius: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sub-pixel ZNCC peak of the first-frame patches `idx` within `radius` of `pts`."""
        assert self._patches is not None
        s = self._patches.shape[1]
        out = pts.copy()
        good = np.zeros(len(pts), dtype=bool)
        for k, (i, c) in enumerate(zip(idx, pts, strict=True)):
            size = (s + 2 * radius, s + 2 * radius)
            search = cv2.getRectSubPix(grey, size, (float(c[0]), float(c[1])))
            res = cv2.matchTemplate(search, self._patches[i], cv2.TM_CCOEFF_NORMED)
            iy, ix = np.unravel_index(int(np.argmax(res)), res.shape)
            if not (0 < ix < 2 * radius and 0 < iy < 2 * radius):
                continue
            if res[iy, ix] < self.min_anchor_score:
                continue
            dx, dy = parabola_peak(res[iy], ix), parabola_peak(res[:, ix], iy)
            out[k] = c + np.array([ix - radius + dx, iy - radius + dy])
            good[k] = True
        return out, good

    def _relocate(
        self, grey: np.ndarray, pts: np.ndarray, idx: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Best ZNCC match of the first-frame patches `idx` within `anchor_search_px` of `pts`,
        searched at half resolution."""
        assert self._half_patches is not None
        r = max(self.anchor_search_px // 2, 1)
        s = self._half_patches.shape[1]
        margin = 2 * (r + s) + 4
        lo = 2 * np.floor((pts.min(axis=0) - margin) / 2)
        hi = pts.max(axis=0) + margin
        size = tuple(int(v) for v in 2 * np.ceil((hi - lo) / 2))
        crop = cv2.getRectSubPix(
            grey, size, tuple(float(v) for v in lo + 0.5 * (np.array(size) - 1))
        )
        half = cv2.pyrDown(crop)
        out = pts.copy()
        score = np.zeros(len(pts))
        for i, (j, p) in enumerate(zip(idx, pts, strict=True)):
            tpl = self._half_patches[j]
            c = (p - lo) / 2
            search = cv2.getRectSubPix(half, (s + 2 * r, s + 2 * r), (c[0], c[1]))
            res = cv2.matchTemplate(search, tpl, cv2.TM_CCOEFF_NORMED)
            iy, ix = np.unravel_index(int(np.argmax(res)), res.shape)
            dx = parabola_peak(res[iy], ix)
            dy = parabola_peak(res[:, ix], iy)
            out[i] = lo + 2 * (c + np.array([ix - r + dx, iy - r + dy]))
            score[i] = float(res[iy, ix])
        return out, score
