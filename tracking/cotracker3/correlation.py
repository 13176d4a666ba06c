"""Sampling and 4D-correlation features: query support patches against target patches."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def _normalise(coords: Tensor, sizes: tuple[int, ...]) -> Tensor:
    """Map pixel coordinates (align_corners convention) to grid_sample's [-1, 1]."""
    scale = torch.tensor(
        [2.0 / max(s - 1, 1) for s in sizes], dtype=coords.dtype, device=coords.device
    )
    return coords * scale - 1


def sample_bilinear(fmap: Tensor, xy: Tensor) -> Tensor:
    """Sample (B, C, H, W) at pixel coords xy (B, ..., 2) with border clamping -> (B, C, ...)."""
    B, C, H, W = fmap.shape
    grid = _normalise(xy.reshape(B, -1, 1, 2), (W, H))
    out = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(B, C, *xy.shape[1:-1])


def sample_trilinear(volume: Tensor, txy: Tensor) -> Tensor:
    """Sample (B, C, T, H, W) at (t, x, y) points (B, ..., 3) with border clamping -> (B, C, ...)."""
    B, C, T, H, W = volume.shape
    xyt = txy[..., [1, 2, 0]].reshape(B, -1, 1, 1, 3)
    grid = _normalise(xyt, (W, H, T))
    out = F.grid_sample(volume, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(B, C, *txy.shape[1:-1])


def patch_offsets(radius: int, device: torch.device | None = None) -> Tensor:
    """(2r+1, 2r+1, 2) offsets; element [i, j] is (dx, dy) = (i - r, j - r): x is the major axis."""
    d = torch.linspace(-radius, radius, 2 * radius + 1, device=device)
    dx, dy = torch.meshgrid(d, d, indexing="ij")
    return torch.stack([dx, dy], dim=-1)


def query_support(fmaps: Tensor, frames: Tensor, xy: Tensor, radius: int) -> Tensor:
    """Support patches around each query in its own frame.

    fmaps (B, T, C, H, W) at one level, frames (B, N) integer frame indices (clamped at the
    borders), xy (B, N, 2) in level units -> (B, N, P, C) with P = (2r+1)^2 in patch order.
    """
    B, N = frames.shape
    offsets = patch_offsets(radius, xy.device).reshape(1, 1, -1, 2)
    pts_xy = xy[:, :, None, :] + offsets
    t = frames.to(xy.dtype)[:, :, None, None].expand(-1, -1, offsets.shape[2], 1)
    feats = sample_trilinear(fmaps.permute(0, 2, 1, 3, 4), torch.cat([t, pts_xy], dim=-1))
    return feats.permute(0, 2, 3, 1)


def target_patches(fmaps: Tensor, xy: Tensor, radius: int) -> Tensor:
    """Patches around the current estimates in every frame.

    fmaps (B, T, C, H, W), xy (B, T, N, 2) in level units -> (B, T, N, P, C).
    """
    B, T, C, H, W = fmaps.shape
    N = xy.shape[2]
    offsets = patch_offsets(radius, xy.device).reshape(1, 1, -1, 2)
    pts = xy.reshape(B * T, N, 1, 2) + offsets
    # A depth-1 volume (t = 0) samples exactly like the reference's 5-D call.
    txy = torch.cat([torch.zeros_like(pts[..., :1]), pts], dim=-1)
    feats = sample_trilinear(fmaps.reshape(B * T, C, 1, H, W), txy)  # (BT, C, N, P)
    return feats.permute(0, 2, 3, 1).reshape(B, T, N, -1, C)


def correlation_volume(targets: Tensor, support: Tensor) -> Tensor:
    """Dot products of every target sample with every query support sample.

    targets (B, T, N, P, C), support (B, N, P, C) -> (B, T, N, P*P) flattened as
    (target offset, query offset), target slowest; no 1/sqrt(C) scaling.
    """
    B, T, N, P, C = targets.shape
    corr = torch.einsum("btnpc,bnqc->btnpq", targets, support)
    return corr.reshape(B, T, N, P * P)


class CorrMlp(nn.Module):
    """Shared MLP embedding a flattened 4D correlation (49*49) into 256 channels (exact GELU)."""

    def __init__(self, in_features: int = 49 * 49, hidden: int = 384, out_features: int = 256):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, out_features)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))
