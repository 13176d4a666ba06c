"""Sparse stereo matching on a rectified pair: ZNCC along the epipolar row with shiftable
windows (or, with `aggregate`, semi-global matching on rays ending at each point; or, with
`segments`, dense semi-global matching or cost-volume filtering refined by colour-segment
planes), LK sub-pixel refinement, and a left-right consistency check."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import cv2
import numpy as np

from tracking.classical.costfilter import filtered_costs, filtered_disparities
from tracking.classical.dense import dense_disparities, left_right_consistent
from tracking.classical.patches import parabola_offsets, to_grey
from tracking.classical.segments import colour_segments, segment_fill
from tracking.classical.sgm import aggregate_rays, census, ray_costs, ray_intensity_steps
from tracking.classical.zncc import row_zncc_batch
from tracking.interfaces import StereoResult, check_pair, check_points

COST_CELLS_PER_BATCH = 1 << 22  # ray cost cells per batch of points (float32, plus temporaries)
POINTS_PER_BATCH = 256  # points searched together in the window modes (about 1 GB at 1080p)
WindowMode = Literal["centred", "fallback", "best"]
DenseMethod = Literal["sgm", "filter", "sgm+filter"]
DENSE_METHODS = get_args(DenseMethod)
SEGMENT_CONTEXT_ROWS = 48  # rows of dense context above and below the points (segments mode)
DENSE_P1, DENSE_P2 = 1.0, 10.0  # SGM penalties on the AD-census scale (0..2) of segments mode
# Peak memory of segments mode in float32 cost volumes (rows x width x disparities), measured on
# a 1080p pair with 65 disparities: 2.0 GB for sgm, 3.2 GB for sgm+filter (about 4 and 6 volumes).
DENSE_PEAK_VOLUMES = 6


def window_offsets(radius: int, shifted: bool) -> np.ndarray:
    """Patch-centre offsets to try: the centred window, plus four corner-shifted ones.

    A point next to a depth edge is matched by whichever window lies on its own surface.
    """
    if not shifted:
        return np.zeros((1, 2))
    s = float(radius)
    return np.array([[0.0, 0.0], [-s, -s], [s, -s], [-s, s], [s, s]])


@dataclass
class EpipolarMatcher:
    """Finds each left point in the right image of a rectified pair (a `StereoMatcher`).

    The right point lies on the same row at x - d, d in [min_disparity_px, max_disparity_px]
    (None: as far as the image edge). `score` is the ZNCC peak; `valid` means a peak inside the
    range, a textured patch, and agreement of the right-to-left search within `lr_tolerance_px`.
    `windows`: "centred" uses the window centred on the point; "best" the best of it and four
    corner-shifted ones (robust at depth edges and next to saturated or flat areas, 5x the cost);
    "fallback" tries the centred one first and the shifted ones only where it fails.
    With `fill_occlusions`, points left without a consistent match still get an answer (kept
    `valid` False) from their consistent neighbours on the row, within `fill_reach_px`.

    `aggregate` replaces the window search by semi-global matching (`tracking.classical.sgm`):
    census costs of `census_radius`, SGM penalties `p1` and `p2` (lowered across intensity
    steps, `p2_gamma`) on `path_directions` rays of `path_length_px` ending at each point; the
    left-right check compares sub-pixel disparities and `score` is the ZNCC of the
    `patch_radius` patch at the answer. It is more accurate next to depth edges and on weak
    texture (Middlebury motorcycle, textured half, occlusions filled: 88 % within 1 px against
    83 % for "best" ZNCC windows of the same radius) but about 10x slower per point, its cost
    grows with the disparity range, and it census-transforms both whole images: for offline
    matching, not the live tracker.

    `segments` goes further (offline only, seconds per pair): dense AD-census semi-global
    matching of the rows around the points in both views (`tracking.classical.dense`), the
    left-right check at `lr_tolerance_px`, and for the points that fail it the disparity
    plane of their colour segment (`segment_scale`, `segment_min_size`; see
    `tracking.classical.segments`), else the background disparity on their row. Every point
    gets an answer (inside its range); `valid` is the left-right check, texture and score.
    Motorcycle, textured half, 1500 points: 90 % within 1 px (aggregate mode: 88 %), about
    4 s on 2 cores. Needs a finite `max_disparity_px`.
    `method` picks the dense core: "sgm" the one above; "filter" cost-volume filtering
    (`tracking.classical.costfilter`, Hosni et al.: colour and gradient costs smoothed by the
    colour-guided filter, winner per pixel), 89 %, about 5 s; "sgm+filter" SGM over the sum of
    the AD-census and the guided-filtered costs, about 8 s. Over all the textured pixels:
    sgm 90.5 %, filter 89.3 %, sgm+filter 91.1 % within 1 px.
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
    fill_occlusions: bool = False
    fill_reach_px: int = 30
    aggregate: bool = False
    census_radius: int = 3
    path_length_px: int = 15
    path_directions: int = 16
    p1: float = 15.0
    p2: float = 200.0
    p2_gamma: float = 8.0
    segments: bool = False
    segment_scale: float = 100.0
    segment_min_size: int = 30
    plane_tolerance_px: float = 1.0
    plane_min_support: float = 0.1
    method: DenseMethod = "sgm"
    dense_memory_limit_gb: float = 8.0

    @property
    def reach_px(self) -> int:
        """How far from a point (px) the matcher reads the image, along and across the row, for
        a caller that hands it a crop: shifted windows and the LK refinement of a shifted window
        reach twice the patch radius, plus the derivative and interpolation kernels."""
        r = self.patch_radius
        reach = (r if self.windows == "centred" and not self.fill_occlusions else 2 * r) + 2
        if self.aggregate:
            reach = max(reach, self.path_length_px + self.census_radius + 1)
        if self.fill_occlusions:
            reach += self.fill_reach_px
        if self.segments:
            reach = max(reach, SEGMENT_CONTEXT_ROWS)
        return reach

    def match(self, left: np.ndarray, right: np.ndarray, points_xy: np.ndarray) -> StereoResult:
        """Match `points_xy` (left rectified pixels) into the right image."""
        n = len(check_points(points_xy, left.shape, "left points"))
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
        if self.segments:
            return self._match_segments(left, right, images, pts, d_min, d_max)
        codes = None
        if self.aggregate:
            codes = (census(left8, self.census_radius), census(right8, self.census_radius))
        if len(pts) > POINTS_PER_BATCH:  # each point's search holds a few MB of windows
            b = POINTS_PER_BATCH
            parts = [
                self._match_points(
                    images, codes, pts[k : k + b], d_min[k : k + b], d_max[k : k + b]
                )
                for k in range(0, len(pts), b)
            ]
            return StereoResult(
                points_right_xy=np.vstack([r.points_right_xy for r in parts]),
                score=np.concatenate([r.score for r in parts]),
                valid=np.concatenate([r.valid for r in parts]),
            )
        return self._match_points(images, codes, pts, d_min, d_max)

    def _match_points(
        self,
        images: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        codes: tuple[np.ndarray, np.ndarray] | None,
        pts: np.ndarray,
        d_min: np.ndarray,
        d_max: np.ndarray,
    ) -> StereoResult:
        """The window (or, with census `codes`, ray-aggregated) modes on one batch of points."""
        n = len(pts)
        out = np.full((n, 2), np.nan)
        score = np.zeros(n)
        valid = np.zeros(n, dtype=bool)
        first = "best" if self.windows == "best" else "centred"
        todo = np.arange(n)
        if codes is not None:
            out, score, valid = self._match_aggregated(images, codes, pts, d_min, d_max)
            todo = todo[~valid]
        for mode in (
            () if self.aggregate else (first, "best") if self.windows == "fallback" else (first,)
        ):
            o, sc, v = self._match(images, pts[todo], d_min[todo], d_max[todo], mode == "best")
            out[todo], score[todo], valid[todo] = o, sc, v
            todo = todo[~v]
            if len(todo) == 0:
                break
        if self.fill_occlusions and len(todo):
            out[todo] = self._fill(images, codes, pts[todo], d_min[todo], d_max[todo], out[todo])
        return StereoResult(points_right_xy=out, score=score, valid=valid)

    def _match_segments(
        self,
        left: np.ndarray,
        right: np.ndarray,
        images: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        pts: np.ndarray,
        d_min: np.ndarray,
        d_max: np.ndarray,
    ) -> StereoResult:
        """Dense SGM over the rows around the points, segment-plane answers where the
        left-right check fails, then ZNCC score and texture as in the other modes."""
        left8, right8, left32, right32 = images
        if not np.all(np.isfinite(d_max)):
            raise ValueError("the segments mode needs a finite max_disparity_px")
        height, width = left8.shape
        px = np.clip(np.rint(pts[:, 0]), 0, width - 1).astype(np.int64)
        py = np.clip(np.rint(pts[:, 1]), 0, height - 1).astype(np.int64)
        lo = int(max(np.floor(d_min.min()), 0))
        n_disp = max(int(min(np.ceil(d_max.max()), width - 1)) - lo + 1, 1)
        y0 = max(int(py.min()) - SEGMENT_CONTEXT_ROWS, 0)
        y1 = min(int(py.max()) + SEGMENT_CONTEXT_ROWS + 1, height)
        rows = slice(y0, y1)
        self._check_dense_memory(y1 - y0, width, n_disp)
        disp_left, disp_right = self.dense_maps(left[rows], right[rows], lo, n_disp)
        consistent = left_right_consistent(disp_left, disp_right, self.lr_tolerance_px)
        cy = py - y0
        disparity = disp_left[cy, px]
        ok = consistent[cy, px]
        todo = np.flatnonzero(~ok)
        if len(todo):
            labels = colour_segments(left[rows], self.segment_scale, self.segment_min_size)
            filled = segment_fill(
                disp_left, consistent, labels, px[todo], cy[todo],
                self.plane_tolerance_px, self.plane_min_support,
            )  # fmt: skip
            disparity[todo] = np.where(np.isfinite(filled), filled, disparity[todo])
        inside = (disparity >= d_min) & (disparity <= d_max)
        disparity = np.clip(disparity, d_min, d_max)
        out = np.column_stack([pts[:, 0] - disparity, pts[:, 1]])
        curves, tpl_std = row_zncc_batch(
            left32, right32, pts, out[:, 0], np.ones(len(pts), int), self.patch_radius
        )
        score = curves[:, 0]
        valid = ok & inside & (tpl_std >= self.min_patch_std) & (score >= self.min_score)
        return StereoResult(points_right_xy=out, score=score, valid=valid)

    def _check_dense_memory(self, rows: int, width: int, n_disp: int) -> None:
        """Refuse, before allocating, a dense problem whose cost volumes would exceed the limit."""
        need_gb = DENSE_PEAK_VOLUMES * rows * width * n_disp * 4 / 1e9
        if need_gb > self.dense_memory_limit_gb:
            raise ValueError(
                f"the segments mode would need about {need_gb:.1f} GB for {rows} rows x {width} px "
                f"x {n_disp} disparities (dense_memory_limit_gb {self.dense_memory_limit_gb:g}): "
                "lower max_disparity_px, match points from fewer rows per call, or raise the limit"
            )

    def dense_maps(
        self, left: np.ndarray, right: np.ndarray, d_lo: int, n_disp: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Left-view and right-view disparity maps of a rectified pair (or a crop of its rows) at
        disparities d_lo .. d_lo + n_disp - 1, by `method`: the dense core of segments mode."""
        if self.method not in DENSE_METHODS:
            raise ValueError(f"method must be one of {list(DENSE_METHODS)}, got {self.method!r}")
        if self.method == "filter":
            return filtered_disparities(left, right, d_lo, n_disp)
        extra = filtered_costs(left, right, d_lo, n_disp) if self.method == "sgm+filter" else None
        return dense_disparities(
            left, right, to_grey(left), to_grey(right), d_lo, n_disp, DENSE_P1, DENSE_P2,
            self.p2_gamma, extra_costs=extra,
        )  # fmt: skip

    def _fill(
        self,
        images: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        codes: tuple[np.ndarray, np.ndarray] | None,
        pts: np.ndarray,
        d_min: np.ndarray,
        d_max: np.ndarray,
        current: np.ndarray,
    ) -> np.ndarray:
        """Answers for points without a consistent match (mostly ones the right camera cannot
        see): the smaller disparity of the nearest consistent points left and right on the row,
        the usual occlusion fill, since what hides a point is nearer than it. Probes are 2 px
        apart up to 16 px, 4 px apart beyond (to `fill_reach_px`: next to the left image edge a
        consistent probe lies at least one disparity in)."""
        width = images[0].shape[1]
        near = np.arange(2, min(16, self.fill_reach_px) + 1, 2)
        steps = np.concatenate([near, np.arange(20, self.fill_reach_px + 1, 4)]).astype(float)
        owner = np.repeat(np.arange(len(pts)), 2 * len(steps))
        dx = np.tile(np.concatenate([-steps, steps]), len(pts))
        probe = np.column_stack([pts[owner, 0] + dx, pts[owner, 1]])
        inside = (probe[:, 0] >= 0) & (probe[:, 0] <= width - 1)
        owner, dx, probe = owner[inside], dx[inside], probe[inside]
        if codes is None:
            o, _, v = self._match(images, probe, d_min[owner], d_max[owner], shifted=True)
        else:
            o, _, v = self._match_aggregated(images, codes, probe, d_min[owner], d_max[owner])
        disparity = probe[:, 0] - o[:, 0]
        out = current.copy()
        for i in range(len(pts)):
            nearest = []
            for side in (dx < 0, dx > 0):
                sel = np.flatnonzero((owner == i) & side & v)
                if len(sel):
                    nearest.append(disparity[sel[np.argmin(np.abs(dx[sel]))]])
            if nearest:
                out[i] = (pts[i, 0] - min(nearest), pts[i, 1])
        return out

    def _match_aggregated(
        self,
        images: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        codes: tuple[np.ndarray, np.ndarray],
        pts: np.ndarray,
        d_min: np.ndarray,
        d_max: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Semi-global matching at each point (nearest pixel), parabola sub-pixel peak, the
        same aggregation from the right image for the left-right check, then ZNCC score."""
        left8, right8, left32, right32 = images
        width = left8.shape[1]
        px = np.clip(np.rint(pts[:, 0]), 0, width - 1).astype(np.int64)
        py = np.clip(np.rint(pts[:, 1]), 0, left8.shape[0] - 1).astype(np.int64)
        lo = np.maximum(np.ceil(d_min), 0).astype(np.int64)
        hi = np.floor(np.minimum(d_max, px)).astype(np.int64)
        d, sub, interior = self._sgm(codes, left8, px, py, lo, hi, sign=1)
        n = len(pts)
        out = np.full((n, 2), np.nan)
        found = d >= 0
        out[found] = np.column_stack([pts[:, 0] - sub, pts[:, 1]])[found]
        valid = found & interior
        idx = np.flatnonzero(valid)
        if len(idx):
            qx = px[idx] - d[idx]
            back_hi = np.minimum(hi[idx], width - 1 - qx)
            codes_r = (codes[1], codes[0])
            _, sub_back, _ = self._sgm(codes_r, right8, qx, py[idx], lo[idx], back_hi, sign=-1)
            valid[idx] = np.abs(sub_back - sub[idx]) <= self.lr_tolerance_px
        score = np.zeros(n)
        if np.any(found):
            curves, tpl_std = row_zncc_batch(
                left32, right32, pts[found], out[found, 0], np.ones(int(found.sum()), int),
                self.patch_radius,
            )  # fmt: skip
            score[found] = curves[:, 0]
            valid[found] &= (tpl_std >= self.min_patch_std) & (score[found] >= self.min_score)
        if self.refine_lk and np.any(valid):
            zero = np.zeros((int(valid.sum()), 2))
            out[valid] = self._refine(left8, right8, pts[valid], out[valid], zero)
        return out, score, valid

    def _sgm(
        self,
        codes: tuple[np.ndarray, np.ndarray],
        grey: np.ndarray,
        px: np.ndarray,
        py: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        sign: int,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Integer disparity (-1: empty range), sub-pixel disparity and whether the winner lies
        inside the range, in batches of points sized to bound the memory of the cost volume."""
        n = len(px)
        d = np.full(n, -1, np.int64)
        sub = np.full(n, np.nan)
        interior = np.zeros(n, dtype=bool)
        span_max = int(np.max(hi - lo, initial=0)) + 1
        per_point = self.path_directions * (self.path_length_px + 1) * span_max
        batch = max(1, COST_CELLS_PER_BATCH // per_point)
        for start in range(0, n, batch):
            sl = slice(start, start + batch)
            ok = np.flatnonzero(hi[sl] >= lo[sl]) + start
            if len(ok) == 0:
                continue
            n_disp = int(np.max(hi[ok] - lo[ok])) + 1
            cost = ray_costs(
                codes[0], codes[1], px[ok], py[ok], lo[ok], hi[ok], n_disp,
                self.path_directions, self.path_length_px, sign,
            )  # fmt: skip
            steps = ray_intensity_steps(
                grey, px[ok], py[ok], self.path_directions, self.path_length_px
            )
            total = aggregate_rays(cost, steps, self.p1, self.p2, self.p2_gamma)
            k = np.argmin(total, axis=1)
            span = hi[ok] - lo[ok] + 1
            d[ok] = lo[ok] + k
            sub[ok] = d[ok] + parabola_offsets(-total, k)
            interior[ok] = ((k > 0) & (k < span - 1)) | (span == 1)
        return d, sub, interior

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
        d_hi = np.minimum(d_max, pts[:, 0])
        x_r, score, used, interior = self._search(
            left32, right32, pts, pts[:, 0] - d_hi, d_hi - d_min, offsets
        )
        valid = np.isfinite(x_r) & (score >= self.min_score) & interior
        found = np.isfinite(x_r)
        out[found] = np.column_stack([x_r, pts[:, 1]])[found]
        if self.refine_lk and np.any(valid):
            out[valid] = self._refine(left8, right8, pts[valid], out[valid], used[valid])
        idx = np.flatnonzero(valid)
        if len(idx):
            back_hi = np.minimum(d_max[idx], width - 1 - out[idx, 0])
            x_back, _, _, _ = self._search(
                right32, left32, out[idx], out[idx, 0] + d_min[idx], back_hi - d_min[idx], offsets
            )
            valid[idx] = np.abs(x_back - pts[idx, 0]) <= self.lr_tolerance_px
        return out, np.where(np.isfinite(score), score, 0.0), valid

    def _search(
        self,
        src32: np.ndarray,
        dst32: np.ndarray,
        pts: np.ndarray,
        x_lo: np.ndarray,
        span: np.ndarray,
        offsets: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Best ZNCC peak of each patch at `pts` of `src32` among dst columns x_lo..x_lo+span
        on the same row, over the window offsets: (x, score, offset, peak inside the range);
        x is nan where no textured window or no range exists."""
        n = len(pts)
        best_x = np.full(n, np.nan)
        best_score = np.full(n, -np.inf)
        best_offset = np.zeros((n, 2))
        interior = np.zeros(n, dtype=bool)
        ok = span >= 0
        if not np.any(ok):
            return best_x, best_score, best_offset, interior
        idx = np.flatnonzero(ok)
        steps = np.floor(span[idx]).astype(int) + 1
        for off in offsets:
            curves, tpl_std = row_zncc_batch(
                src32, dst32, pts[idx] + off, x_lo[idx] + off[0], steps, self.patch_radius
            )
            k = np.argmax(curves, axis=1)
            peak = curves[np.arange(len(idx)), k]
            better = (tpl_std >= self.min_patch_std) & (peak > best_score[idx])
            sel = idx[better]
            best_score[sel] = peak[better]
            best_x[sel] = x_lo[sel] + k[better] + parabola_offsets(curves[better], k[better])
            best_offset[sel] = off
            interior[sel] = ((k > 0) & (k < steps - 1) | (steps == 1))[better]
        return best_x, best_score, best_offset, interior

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
