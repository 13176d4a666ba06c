"""Shared CoTracker3 core: checkpoint layout, embeddings and the iterative refinement loop."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tracking.cotracker3.correlation import (
    CorrMlp,
    correlation_volume,
    query_support,
    target_patches,
)
from tracking.cotracker3.encoder import BasicEncoder, feature_pyramid, l2_normalize
from tracking.cotracker3.transformer import UpdateTransformer

MODEL_RESOLUTION: tuple[int, int] = (384, 512)  # (H, W) the models were trained at
STRIDE = 4
LATENT_DIM = 128
INPUT_DIM = 1110

# per refinement iteration: correlation volumes and MLP outputs (one per level), tokens, delta
RefineTrace = list[dict[str, Tensor | list[Tensor]]]


def posenc(x: Tensor, num_degrees: int = 10) -> Tensor:
    """[x, sin(2^k x), sin(2^k x + pi/2)] for k < num_degrees, components inner (4 -> 84)."""
    scales = torch.tensor([2.0**k for k in range(num_degrees)], dtype=x.dtype, device=x.device)
    xb = (x[..., None, :] * scales[:, None]).reshape(*x.shape[:-1], -1)
    return torch.cat([x, torch.sin(torch.cat([xb, xb + 0.5 * math.pi], dim=-1))], dim=-1)


def sincos_time_embedding(dim: int, length: int) -> Tensor:
    """(1, length, dim) sinusoidal embedding of positions 0..length-1 (sin half, then cos half)."""
    omega = 1.0 / 10000 ** (torch.arange(dim // 2, dtype=torch.float64) / (dim / 2.0))
    out = torch.arange(length, dtype=torch.float64)[:, None] * omega[None]
    return torch.cat([torch.sin(out), torch.cos(out)], dim=1)[None].float()


class CoTracker3Base(nn.Module):
    """Modules and per-window refinement shared by the online and offline models.

    Attribute names follow the official checkpoints (``fnet``, ``updateformer``, ``corr_mlp``,
    buffer ``time_emb``) so ``scaled_online.pth`` / ``scaled_offline.pth`` load strictly.
    """

    time_emb: Tensor  # registered buffer (1, window_len, INPUT_DIM)

    def __init__(
        self,
        window_len: int,
        corr_radius: int = 3,
        corr_levels: int = 4,
        num_virtual_tracks: int = 64,
        model_resolution: tuple[int, int] = MODEL_RESOLUTION,
    ) -> None:
        super().__init__()
        self.window_len = window_len
        self.stride = STRIDE
        self.corr_radius = corr_radius
        self.corr_levels = corr_levels
        self.latent_dim = LATENT_DIM
        self.model_resolution = model_resolution
        self.fnet = BasicEncoder(3, LATENT_DIM, STRIDE)
        self.updateformer = UpdateTransformer(INPUT_DIM, num_virtual_tracks=num_virtual_tracks)
        self.corr_mlp = CorrMlp((2 * corr_radius + 1) ** 4, 384, 256)
        self.register_buffer("time_emb", sincos_time_embedding(INPUT_DIM, window_len))
        # Frames per encoder call (None: all at once, as the reference). Frames are encoded
        # independently, so this changes float32 rounding at most (nothing, with 2 threads
        # here); one frame at a time stays in CPU cache: 0.32 vs 0.50 s/frame at 384x512.
        self.encoder_batch: int | None = 1

    def set_fast(self, fast: bool = True) -> None:
        """Select the optimised transformer path or the exact one (the reference's order of
        operations); they differ only by float32 rounding."""
        self.updateformer.set_fast(fast)

    @staticmethod
    def check_input(video: Tensor) -> None:
        """Raise ValueError unless video is (B, T, 3, H, W) with H, W multiples of 4 and >= 32."""
        if video.ndim != 5 or video.shape[2] != 3:
            raise ValueError(f"video must be (B, T, 3, H, W), got {tuple(video.shape)}")
        H, W = video.shape[-2:]
        if H % STRIDE or W % STRIDE or H < 32 or W < 32:
            raise ValueError(f"H and W must be multiples of 4 and >= 32, got {H}x{W}")

    def encode(self, frames: Tensor) -> Tensor:
        """(B, T, 3, H, W) frames in [-1, 1] -> L2-normalised features (B, T, 128, H/4, W/4)."""
        B, T, C, H, W = frames.shape
        flat = frames.reshape(B * T, C, H, W)
        if self.encoder_batch is None or self.encoder_batch >= B * T:
            fmaps = self.fnet(flat)
        else:
            fmaps = torch.cat([self.fnet(c) for c in flat.split(self.encoder_batch)])
        return l2_normalize(fmaps).reshape(B, T, *fmaps.shape[1:])

    def pyramid(self, fmaps: Tensor) -> list[Tensor]:
        """Correlation pyramid of normalised features."""
        return feature_pyramid(fmaps, self.corr_levels)

    def support_pyramid(self, pyramid: list[Tensor], frames: Tensor, xy: Tensor) -> list[Tensor]:
        """Query support patches per level: frames (B, N) long, xy (B, N, 2) in feat units."""
        return [
            query_support(fmaps, frames, xy / 2**i, self.corr_radius)
            for i, fmaps in enumerate(pyramid)
        ]

    def time_embedding(self, length: int) -> Tensor:
        """The (1, length, 1110) time embedding, linearly resampled when length != window_len."""
        if length == self.time_emb.shape[1]:
            return self.time_emb
        emb = F.interpolate(self.time_emb.permute(0, 2, 1), size=length, mode="linear")
        return emb.permute(0, 2, 1)

    def refine(
        self,
        pyramid: list[Tensor],
        support: list[Tensor],
        coords: Tensor,
        vis: Tensor,
        conf: Tensor,
        iters: int,
        trace: RefineTrace | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Iteratively update tracks over one window.

        coords (B, T, N, 2) in feat units, vis/conf (B, T, N) logits. Returns the final
        (coords, vis, conf) in the same units. If ``trace`` is a list, each iteration appends
        its intermediates (correlation inputs/outputs, transformer input and output).
        """
        B, T, N, _ = coords.shape
        time_emb = self.time_embedding(T)
        scale = torch.tensor(
            [self.model_resolution[1] / self.stride, self.model_resolution[0] / self.stride],
            dtype=coords.dtype,
            device=coords.device,
        )
        for _ in range(iters):
            coords = coords.detach()
            volumes = [
                correlation_volume(target_patches(fmaps, coords / 2**i, self.corr_radius), supp)
                for i, (fmaps, supp) in enumerate(zip(pyramid, support, strict=True))
            ]
            corr = [self.corr_mlp(v) for v in volumes]
            zero = coords.new_zeros(B, 1, N, 2)
            fwd = torch.cat([coords[:, :-1] - coords[:, 1:], zero], dim=1) / scale
            bwd = torch.cat([zero, coords[:, 1:] - coords[:, :-1]], dim=1) / scale
            tokens = torch.cat(
                [vis[..., None], conf[..., None], *corr, posenc(torch.cat([fwd, bwd], dim=-1))],
                dim=-1,
            )
            tokens = tokens.permute(0, 2, 1, 3) + time_emb[:, None]
            delta = self.updateformer(tokens)
            if trace is not None:
                trace.append(
                    {"corr_in": volumes, "corr_out": corr, "tokens": tokens, "delta": delta}
                )
            delta = delta.permute(0, 2, 1, 3)
            coords = coords + delta[..., :2]
            vis = vis + delta[..., 2]
            conf = conf + delta[..., 3]
        return coords, vis, conf
