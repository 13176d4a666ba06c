"""CoTracker3 offline model: the whole clip in one window, time embedding resampled to T."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from tracking.cotracker3.model import CoTracker3Base, RefineTrace


class CoTracker3Offline(CoTracker3Base):
    """Non-causal tracker over a whole clip (``scaled_offline.pth``, window_len 60)."""

    def __init__(self, window_len: int = 60, **kwargs: Any) -> None:
        super().__init__(window_len=window_len, **kwargs)

    def forward(
        self,
        video: Tensor,
        queries: Tensor,
        iters: int = 4,
        trace: RefineTrace | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Track queries through a clip.

        video (B, T, 3, H, W) RGB 0..255, queries (B, N, 3) rows (t, x, y) in input pixels.
        Returns coords (B, T, N, 2) in input pixels and vis, conf (B, T, N) probabilities.
        """
        self.check_input(video)
        B, T = video.shape[:2]
        N = queries.shape[1]
        pyramid = self.pyramid(self.encode(2 * (video / 255.0) - 1.0))
        frames = queries[..., 0].long()
        xy = queries[..., 1:3] / self.stride
        support = self.support_pyramid(pyramid, frames, xy)
        coords = xy[:, None].expand(B, T, N, 2)
        zeros = xy.new_zeros(B, T, N)
        coords, vis, conf = self.refine(pyramid, support, coords, zeros, zeros, iters, trace)
        return coords * float(self.stride), torch.sigmoid(vis), torch.sigmoid(conf)
