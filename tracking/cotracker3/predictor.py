"""User-facing predictors: resize to the model resolution, rescale coordinates, threshold."""

from __future__ import annotations

import contextlib
import functools
import logging
import re
from pathlib import Path
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from tracking.cotracker3.model import CoTracker3Base
from tracking.cotracker3.offline import CoTracker3Offline
from tracking.cotracker3.online import CoTracker3Online

log = logging.getLogger(__name__)

SUPPORT_GRID_SIZE = 6
OFFLINE_VIS_THRESHOLD = 0.9  # on vis
ONLINE_VIS_THRESHOLD = 0.6  # on vis * conf
PREDICTOR_ITERS = 6


class Prediction(NamedTuple):
    """Tracks in input-video pixels (B, T, N, 2), visibility flags and probabilities (B, T, N)
    of frames ``[first_frame, first_frame + T)``."""

    tracks: Tensor
    visible: Tensor
    vis: Tensor
    conf: Tensor
    first_frame: int = 0


def grid_points(size: int, extent: tuple[int, int], device: torch.device | None = None) -> Tensor:
    """(1, size*size, 2) xy grid over an (H, W) extent, margin W/64, row-major (y outer)."""
    H, W = extent
    if size == 1:
        return torch.tensor([W / 2, H / 2], device=device)[None, None]
    margin = W / 64
    ys = torch.linspace(margin, H - margin, size, device=device)
    xs = torch.linspace(margin, W - margin, size, device=device)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], dim=-1).reshape(1, -1, 2)


def resize_video(video: Tensor, shape: tuple[int, int]) -> Tensor:
    """Bilinear (align_corners=True, no antialias) resize of (B, T, 3, H, W) frames."""
    B, T, C, H, W = video.shape
    out = F.interpolate(video.reshape(B * T, C, H, W), shape, mode="bilinear", align_corners=True)
    return out.reshape(B, T, C, *shape)


def scale_xy(size_from: tuple[int, int], size_to: tuple[int, int], ref: Tensor) -> Tensor:
    """Per-axis (x, y) factor mapping align-corners pixel coords between two (H, W) sizes."""
    (h0, w0), (h1, w1) = size_from, size_to
    return ref.new_tensor([(w1 - 1) / (w0 - 1), (h1 - 1) / (h0 - 1)])


def _with_frame(xy: Tensor, frame: float) -> Tensor:
    return torch.cat([torch.full_like(xy[..., :1], frame), xy], dim=-1)


@functools.cache
def cpu_has_bf16() -> bool:
    """Whether this CPU does bfloat16 arithmetic natively (AVX512-BF16 or AMX); without it
    CPU bf16 autocast is emulated and far slower than float32."""
    for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
        check = getattr(torch.cpu, name, None)
        if check is not None and check():
            return True
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return re.search(r"\b(avx512_bf16|amx_bf16)\b", cpuinfo) is not None


def usable_amp_dtype(device: torch.device, dtype: torch.dtype | None) -> torch.dtype | None:
    """``dtype`` where autocast to it is worth running on ``device``, else None (float32):
    any on CUDA; on CPU bfloat16 only where the CPU has bf16 instructions."""
    if dtype is None or device.type == "cuda":
        return dtype
    if device.type == "cpu" and dtype == torch.bfloat16 and cpu_has_bf16():
        return dtype
    return None


def _autocast(device: torch.device, dtype: torch.dtype | None) -> contextlib.AbstractContextManager:
    dtype = usable_amp_dtype(device, dtype)
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


class _Predictor:
    """What both predictors share: the model, its resolution, device, dtype and autocast."""

    def __init__(self, model: CoTracker3Base, amp_dtype: torch.dtype | None) -> None:
        self.model = model.eval()
        self.interp_shape = model.model_resolution
        self.amp_dtype = amp_dtype
        if amp_dtype is not None and usable_amp_dtype(self.device, amp_dtype) is None:
            log.warning(
                "%s autocast not used on %s (CUDA only; bfloat16 also on CPUs with bf16 "
                "instructions): running float32",
                amp_dtype,
                self.device,
            )

    @property
    def dtype(self) -> torch.dtype:
        """Parameter dtype of the model (float32 normally; float64 in precision checks)."""
        return next(self.model.parameters()).dtype

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device


class OfflinePredictor(_Predictor):
    """Tracks queries through a whole clip with :class:`CoTracker3Offline`.

    With explicit queries a 6x6 support grid at frame 0 is added to the model's tracks
    (and dropped from the output), as the reference predictor does.
    """

    model: CoTracker3Offline

    def __init__(self, model: CoTracker3Offline, amp_dtype: torch.dtype | None = None) -> None:
        super().__init__(model, amp_dtype)

    @torch.no_grad()
    def __call__(
        self,
        video: Tensor,
        queries: Tensor | None = None,
        grid_size: int = 0,
        grid_query_frame: int = 0,
        add_support_grid: bool | None = None,
        backward_tracking: bool = False,
    ) -> Prediction:
        """video (B, T, 3, H, W) RGB 0..255; queries (B, N, 3) rows (t, x, y) in video pixels."""
        B, T, _, H, W = video.shape
        device = self.device
        video = resize_video(video.to(device, self.dtype), self.interp_shape)
        if queries is not None:
            queries = queries.to(device, self.dtype).clone()
            queries[:, :, 1:] *= scale_xy((H, W), self.interp_shape, queries)
        elif grid_size > 0:
            pts = grid_points(grid_size, self.interp_shape, device)
            queries = _with_frame(pts, grid_query_frame).repeat(B, 1, 1).to(self.dtype)
        else:
            raise ValueError("give queries or a grid_size > 0 (dense mode is not supported)")
        if add_support_grid is None:
            add_support_grid = grid_size == 0
        n_user = queries.shape[1]
        if add_support_grid:
            grid = _with_frame(grid_points(SUPPORT_GRID_SIZE, self.interp_shape, device), 0.0)
            queries = torch.cat([queries, grid.repeat(B, 1, 1)], dim=1)

        with _autocast(device, self.amp_dtype):
            tracks, vis, conf = self.model(video, queries, iters=PREDICTOR_ITERS)
            if backward_tracking:
                tracks, vis, conf = self._backward(video, queries, tracks, vis, conf)
        tracks, vis, conf = (x.to(self.dtype) for x in (tracks, vis, conf))
        tracks, vis, conf = tracks[:, :, :n_user], vis[:, :, :n_user], conf[:, :, :n_user]
        visible = vis > OFFLINE_VIS_THRESHOLD
        # Each query's own frame is pinned to the query position and marked visible.
        arange = torch.arange(n_user, device=device)
        for b in range(B):
            t_q = queries[b, :n_user, 0].to(torch.int64)
            tracks[b, t_q, arange] = queries[b, :n_user, 1:]
            visible[b, t_q, arange] = True
        tracks = tracks * scale_xy(self.interp_shape, (H, W), tracks)
        return Prediction(tracks, visible, vis, conf)

    def _backward(
        self, video: Tensor, queries: Tensor, tracks: Tensor, vis: Tensor, conf: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Fill the frames before each query frame from a run on the time-reversed clip."""
        T = video.shape[1]
        inv_queries = queries.clone()
        inv_queries[:, :, 0] = T - inv_queries[:, :, 0] - 1
        inv = self.model(video.flip(1), inv_queries, iters=PREDICTOR_ITERS)
        inv_tracks, inv_vis, inv_conf = (x.flip(1) for x in inv)
        before = torch.arange(T, device=video.device)[None, :, None] < queries[:, None, :, 0]
        tracks = torch.where(before[..., None], inv_tracks, tracks)
        return tracks, torch.where(before, inv_vis, vis), torch.where(before, inv_conf, conf)


class OnlinePredictor(_Predictor):
    """Streams a video through :class:`CoTracker3Online`, 8 new frames per call.

    Call :meth:`start`, then :meth:`step` with frames ``[k*8, k*8 + 16)`` for k = 0, 1, ...
    (the last chunk may be shorter, more than 8 frames). Each step returns its chunk's frames
    (``first_frame`` = the chunk's first frame); the first 8 are final, all on the last step.
    """

    model: CoTracker3Online

    def __init__(
        self,
        model: CoTracker3Online,
        add_support_grid: bool = False,
        amp_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(model, amp_dtype)
        self.add_support_grid = add_support_grid
        self.queries: Tensor | None = None
        self.n_user = 0

    def start(
        self,
        video_hw: tuple[int, int],
        queries: Tensor | None = None,
        grid_size: int = 5,
        grid_query_frame: int = 0,
    ) -> None:
        """Reset the model and store the queries (B, N, 3) in pixels of a video_hw video."""
        self.model.init_video_online_processing()
        device = self.device
        if queries is not None:
            queries = queries.to(device, self.dtype).clone()
            queries[:, :, 1:] *= scale_xy(video_hw, self.interp_shape, queries)
            self.n_user = queries.shape[1]
            if self.add_support_grid:
                grid = grid_points(SUPPORT_GRID_SIZE, self.interp_shape, device)
                grid = _with_frame(grid, 0.0).repeat(queries.shape[0], 1, 1)
                queries = torch.cat([queries, grid], dim=1)
        elif grid_size > 0:
            pts = grid_points(grid_size, self.interp_shape, device)
            queries = _with_frame(pts, grid_query_frame).to(self.dtype)
            self.n_user = grid_size**2
        else:
            raise ValueError("give queries or a grid_size > 0")
        self.queries = queries

    @property
    def next_frame(self) -> int:
        """Absolute index of the first frame the next chunk must start with."""
        return self.model.state.ind

    def step(self, chunk: Tensor) -> Prediction:
        """chunk (B, T, 3, H, W) RGB 0..255 starting at :attr:`next_frame`."""
        H, W = chunk.shape[-2:]
        device = self.device
        video = resize_video(chunk.to(device, self.dtype), self.interp_shape)
        return self.step_resized(video, (H, W))

    @torch.no_grad()
    def step_resized(self, video: Tensor, video_hw: tuple[int, int]) -> Prediction:
        """As :meth:`step`, for frames already resized to the model resolution."""
        if self.queries is None:
            raise RuntimeError("call start() first")
        H, W = video_hw
        device = self.queries.device
        first = self.next_frame
        with _autocast(device, self.amp_dtype):
            tracks, vis, conf = self.model(video, self.queries, iters=PREDICTOR_ITERS)
        n = self.n_user
        tracks, vis, conf = (x[:, :, :n].to(self.dtype) for x in (tracks, vis, conf))
        visible = vis * conf > ONLINE_VIS_THRESHOLD
        tracks = tracks * scale_xy(self.interp_shape, (H, W), tracks)
        return Prediction(tracks, visible, vis, conf, first)
