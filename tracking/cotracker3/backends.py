"""CoTracker3 behind the project's tracking interfaces: online point tracker, offline stereo.

``make_point_tracker`` / ``make_stereo_matcher`` are the factories ``tracking.backends`` calls.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from tracking.cotracker3.offline import CoTracker3Offline
from tracking.cotracker3.online import CoTracker3Online
from tracking.cotracker3.predictor import (
    ONLINE_VIS_THRESHOLD,
    OfflinePredictor,
    OnlinePredictor,
    Prediction,
    resize_video,
    usable_amp_dtype,
)
from tracking.cotracker3.weights import load_model
from tracking.interfaces import StereoResult, TrackResult, check_pair, check_points

log = logging.getLogger(__name__)

Emit = Literal["window", "every_frame"]
AMP_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def resolve_device(device: str) -> torch.device:
    """'auto' picks CUDA when available, else CPU."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def autocast_dtype(amp: str | None, device: torch.device) -> torch.dtype | None:
    """Autocast dtype for ``amp``: 'fp16' and 'bf16' on CUDA; on CPU 'bf16' only where the CPU
    has bf16 instructions (AVX512-BF16, AMX), without which it is emulated, far slower than
    float32. Elsewhere None (float32), with a warning."""
    if amp is None:
        return None
    if amp not in AMP_DTYPES:
        raise ValueError(f"amp must be one of {sorted(AMP_DTYPES)} or None, got {amp!r}")
    dtype = usable_amp_dtype(device, AMP_DTYPES[amp])
    if dtype is None:
        log.warning(
            "amp=%s ignored on %s: autocast runs on CUDA, and bf16 also on CPUs with bf16 "
            "instructions (AVX512-BF16 or AMX), which this one lacks; running float32",
            amp,
            device,
        )
        return None
    if device.type == "cuda":
        log.info("CoTracker3 under %s autocast on %s: faster, not equal to float32", amp, device)
    else:
        log.info(
            "CoTracker3 under %s autocast on %s (the CPU has bf16 instructions): not equal to "
            "float32, and not always faster: compare with amp off",
            amp,
            device,
        )
    return dtype


def frame_to_tensor(frame: np.ndarray) -> Tensor:
    """HxWx3 BGR uint8 (OpenCV order) or HxW grey -> (3, H, W) float32 RGB 0..255."""
    if frame.ndim == 2:
        rgb = np.repeat(frame[:, :, None], 3, axis=2)
    elif frame.ndim == 3 and frame.shape[2] == 3:
        rgb = frame[:, :, ::-1]
    else:
        raise ValueError(f"expected an HxW or HxWx3 image, got shape {frame.shape}")
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float()


class CoTrackerOnlineTracker:
    """Temporal point tracker on the CoTracker3 online model (16-frame windows, step 8).

    ``emit="window"`` (default) returns results only once they are final: a window runs when
    8 new frames have arrived and finalises the 8 frames in its first half, so frame f is
    reported when frame ``8*(f//8) + 15`` arrives: a latency of 8..15 frames
    (``latency_frames`` = 15). ``flush`` runs the tail window.

    ``emit="every_frame"`` reports every frame as it arrives (latency 0) by running an extra,
    speculative window over the frames since the last step on every frame; its result is
    reported and its state discarded, so the committed windows are those of the windowed
    mode. Cost: one window per frame instead of one per 8 frames (about 4x the compute on
    CPU with the feature cache). Its estimates for the newest frame see no later frames.
    """

    def __init__(
        self,
        model: CoTracker3Online,
        emit: Emit = "window",
        amp_dtype: torch.dtype | None = None,
        add_support_grid: bool = False,
    ) -> None:
        if emit not in ("window", "every_frame"):
            raise ValueError(f"emit must be 'window' or 'every_frame', got {emit!r}")
        self.model = model.eval()
        self.emit = emit
        self.predictor = OnlinePredictor(model, add_support_grid, amp_dtype)
        self.window = model.window_len
        self.step = model.step
        self.latency_frames = 0 if emit == "every_frame" else self.window - 1
        self._frames: list[Tensor] = []  # resized frames from index self._first on
        self._first = 0
        self._count = 0  # frames seen, including the first
        self._emitted = 0  # frames [0, _emitted) have been reported
        self._hw: tuple[int, int] | None = None
        self._last: Prediction | None = None

    def initialize(self, frame: np.ndarray, points_xy: np.ndarray) -> TrackResult:
        """Start on ``frame`` (index 0) with query points (N, 2) in its pixels."""
        pts = check_points(points_xy, frame.shape, "query points")
        self._hw = frame.shape[:2]
        queries = torch.from_numpy(np.concatenate([np.zeros((len(pts), 1)), pts], axis=1))
        self.predictor.start(self._hw, queries[None].float())
        self._frames, self._first, self._count, self._emitted = [], 0, 0, 1
        self._last = None
        self._push(frame)
        n = len(pts)
        return TrackResult(0, pts.copy(), np.ones(n, dtype=bool), np.ones(n))

    def update(self, frame: np.ndarray) -> list[TrackResult]:
        """Feed the next frame; returns the results that became final, oldest first."""
        if self._hw is None:
            raise RuntimeError("initialize() must be called before update()")
        if frame.shape[:2] != self._hw:
            raise ValueError(f"frame size {frame.shape[:2]} differs from the first {self._hw}")
        self._push(frame)
        ind = self.predictor.next_frame
        if self._count == ind + self.window:
            self._run(self._count)
            out = self._results(ind + self.step if self.emit == "window" else self._count)
            self._frames = self._frames[self.step :]
            self._first += self.step
            return out
        if self.emit == "every_frame":
            return self._speculate()
        return []

    def flush(self) -> list[TrackResult]:
        """Finish the stream: estimate and report every frame not reported yet."""
        if self._hw is None or self._emitted >= self._count:
            return []
        ind = self.predictor.next_frame
        if ind == 0 or self._count - ind > self.step:
            self._run(self._count)
        # Otherwise the pending frames are the second half of the last window: keep those.
        return self._results(self._count)

    def _push(self, frame: np.ndarray) -> None:
        t = frame_to_tensor(frame).to(self.predictor.device, self.predictor.dtype)
        self._frames.append(resize_video(t[None, None], self.predictor.interp_shape)[0, 0])
        self._count += 1

    def _run(self, end: int) -> None:
        """Run the model on frames [next_frame, end)."""
        assert self._hw is not None
        ind = self.predictor.next_frame
        chunk = torch.stack(self._frames[ind - self._first : end - self._first])[None]
        self._last = self.predictor.step_resized(chunk, self._hw)

    def _speculate(self) -> list[TrackResult]:
        """Estimate the newest frame with a throw-away window (every_frame mode)."""
        saved = replace(self.model.state)  # the model replaces, never mutates, its tensors
        last = self._last
        if last is None or self._count > last.first_frame + last.tracks.shape[1]:
            self._run(self._count)
            # Keep the feature cache (bit-identical reuse), discard the rest of the state.
            self.model.state = replace(saved, cache=self.model.state.cache)
        return self._results(self._count)

    def _results(self, end: int) -> list[TrackResult]:
        """Report frames [_emitted, end) from the latest prediction (which holds them all)."""
        last = self._last
        assert last is not None and last.first_frame <= self._emitted
        a, b = self._emitted - last.first_frame, end - last.first_frame
        assert b <= last.tracks.shape[1]
        tracks = last.tracks[0, a:b].cpu().double().numpy()
        score = (last.vis[0, a:b] * last.conf[0, a:b]).cpu().double().numpy()
        out = [
            TrackResult(f, tracks[i].copy(), score[i] > ONLINE_VIS_THRESHOLD, score[i].copy())
            for i, f in enumerate(range(self._emitted, end))
        ]
        self._emitted = max(self._emitted, end)
        return out


class CoTrackerStereoMatcher:
    """Stereo matcher on the CoTracker3 offline model: the pair is a 2-frame video.

    The points are queries at frame 0 (the left image); their position in frame 1 is the
    match. As in the reference predictor a 6x6 support grid is tracked alongside. ``score``
    is the visibility probability in the right image, ``valid`` = score > 0.9. The model reads
    whole frames resized to its input, as it was trained (and as the paper used it), so the 3D
    tracker gives it the whole rectified pair rather than a crop around the points. It tracks
    at the model's input size, so its errors are in those pixels: ``px_per_match_px``.
    """

    whole_frame = True

    def __init__(self, model: CoTracker3Offline, amp_dtype: torch.dtype | None = None) -> None:
        self.predictor = OfflinePredictor(model, amp_dtype)

    def px_per_match_px(self, image_shape: tuple[int, ...]) -> float:
        """Image rows per model-input row for an (H, W, ...) image (the align-corners resize
        the predictor does): 1079 / 383 = 2.82 for 1080 rows at the default 384 x 512."""
        h_px, model_h_px = int(image_shape[0]), int(self.predictor.interp_shape[0])
        return (h_px - 1) / (model_h_px - 1)

    def match(self, left: np.ndarray, right: np.ndarray, points_xy: np.ndarray) -> StereoResult:
        """Find ``points_xy`` (pixels of ``left``) in ``right``."""
        check_pair(left, right)
        pts = check_points(points_xy, left.shape, "left points")
        video = torch.stack([frame_to_tensor(left), frame_to_tensor(right)])[None]
        queries = torch.from_numpy(np.concatenate([np.zeros((len(pts), 1)), pts], axis=1))
        pred = self.predictor(video, queries[None].float())
        right_xy = pred.tracks[0, 1].cpu().double().numpy()
        score = pred.vis[0, 1].cpu().double().numpy()
        return StereoResult(right_xy, score, pred.visible[0, 1].cpu().numpy())


def make_point_tracker(
    weights: str | Path | None = None,
    device: str = "auto",
    emit: Emit = "window",
    fast: bool = False,
    amp: str | None = None,
) -> CoTrackerOnlineTracker:
    """Online tracker from ``scaled_online.pth`` (default weights location unless given)."""
    dev = resolve_device(device)
    model = load_model("online", Path(weights) if weights else None, dev)
    assert isinstance(model, CoTracker3Online)
    model.set_fast(fast)
    return CoTrackerOnlineTracker(model, emit=emit, amp_dtype=autocast_dtype(amp, dev))


def make_stereo_matcher(
    weights: str | Path | None = None,
    device: str = "auto",
    fast: bool = False,
    amp: str | None = None,
) -> CoTrackerStereoMatcher:
    """Stereo matcher from ``scaled_offline.pth`` (default weights location unless given)."""
    dev = resolve_device(device)
    model = load_model("offline", Path(weights) if weights else None, dev)
    assert isinstance(model, CoTracker3Offline)
    model.set_fast(fast)
    return CoTrackerStereoMatcher(model, amp_dtype=autocast_dtype(amp, dev))
