"""Update transformer: time attention per track, space attention through virtual tracks."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class Mlp(nn.Module):
    """Two-layer MLP with a tanh-approximate GELU (the transformer blocks' MLP)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Attention(nn.Module):
    """Multi-head (cross-)attention; ``fused`` switches to scaled_dot_product_attention."""

    def __init__(self, dim: int, num_heads: int = 8, dim_head: int = 48) -> None:
        super().__init__()
        inner = num_heads * dim_head
        self.heads = num_heads
        self.scale = dim_head**-0.5
        self.to_q = nn.Linear(dim, inner)
        self.to_kv = nn.Linear(dim, inner * 2)
        self.to_out = nn.Linear(inner, dim)
        self.fused = False

    def forward(self, x: Tensor, context: Tensor | None = None) -> Tensor:
        B, N1, C = x.shape
        h = self.heads
        context = x if context is None else context
        N2 = context.shape[1]
        q = self.to_q(x).reshape(B, N1, h, C // h).permute(0, 2, 1, 3)
        k, v = self.to_kv(context).chunk(2, dim=-1)
        k = k.reshape(B, N2, h, C // h).permute(0, 2, 1, 3)
        v = v.reshape(B, N2, h, C // h).permute(0, 2, 1, 3)
        if self.fused:
            out = F.scaled_dot_product_attention(q, k, v, scale=self.scale)
        else:
            attn = ((q @ k.transpose(-2, -1)) * self.scale).softmax(dim=-1)
            out = attn @ v
        return self.to_out(out.transpose(1, 2).reshape(B, N1, C))


class AttnBlock(nn.Module):
    """Pre-norm self-attention block (LayerNorms without affine, eps 1e-6)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class CrossAttnBlock(nn.Module):
    """Pre-norm cross-attention block; the context has its own affine LayerNorm (eps 1e-5)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.norm_context = nn.LayerNorm(dim)
        self.cross_attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        x = x + self.cross_attn(self.norm1(x), self.norm_context(context))
        return x + self.mlp(self.norm2(x))


class UpdateTransformer(nn.Module):
    """Maps (B, N, T, 1110) tokens to (B, N, T, 4) updates: (dx, dy) feat units, dvis, dconf."""

    def __init__(
        self,
        input_dim: int = 1110,
        hidden_size: int = 384,
        num_heads: int = 8,
        depth: int = 3,
        num_virtual_tracks: int = 64,
        mlp_ratio: float = 4.0,
    ) -> None:
        super().__init__()
        self.num_virtual_tracks = num_virtual_tracks
        # Attribute names (including the "virual" spelling) match the checkpoint's keys.
        self.virual_tracks = nn.Parameter(torch.randn(1, num_virtual_tracks, 1, hidden_size))
        self.input_transform = nn.Linear(input_dim, hidden_size)
        self.flow_head = nn.Linear(hidden_size, 2)
        self.vis_conf_head = nn.Linear(hidden_size, 2)

        def blocks(kind: type[nn.Module]) -> nn.ModuleList:
            return nn.ModuleList(kind(hidden_size, num_heads, mlp_ratio) for _ in range(depth))

        self.time_blocks = blocks(AttnBlock)
        # Fast path: the first time block sees the virtual tracks identical in every frame (they
        # carry no time embedding), so it is run once on a length-1 sequence and broadcast.
        self.shortcut_virtual = False
        self.space_virtual_blocks = blocks(AttnBlock)
        self.space_point2virtual_blocks = blocks(CrossAttnBlock)
        self.space_virtual2point_blocks = blocks(CrossAttnBlock)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.trunc_normal_(self.flow_head.weight, std=0.001)
        nn.init.trunc_normal_(self.vis_conf_head.weight, std=0.001)

    def set_fast(self, fast: bool) -> None:
        """Fused attention kernel and the virtual-track shortcut: same maths, other rounding."""
        self.shortcut_virtual = fast
        for m in self.modules():
            if isinstance(m, Attention):
                m.fused = fast

    def forward(self, x: Tensor) -> Tensor:
        tokens = self.input_transform(x)
        B, N, T, D = tokens.shape
        V = self.num_virtual_tracks
        M = N + V
        for i, time_block in enumerate(self.time_blocks):
            if i == 0 and self.shortcut_virtual:
                points = time_block(tokens.reshape(B * N, T, D)).reshape(B, N, T, D)
                virtual = time_block(self.virual_tracks.reshape(V, 1, D))
                virtual = virtual.reshape(1, V, 1, D).expand(B, V, T, D)
                tokens = torch.cat([points, virtual], dim=1)
            else:
                if i == 0:
                    tokens = torch.cat([tokens, self.virual_tracks.repeat(B, 1, T, 1)], dim=1)
                tokens = time_block(tokens.reshape(B * M, T, D)).reshape(B, M, T, D)
            space = tokens.permute(0, 2, 1, 3).reshape(B * T, M, D)
            points, virtual = space[:, :N], space[:, N:]
            virtual = self.space_virtual2point_blocks[i](virtual, points)
            virtual = self.space_virtual_blocks[i](virtual)
            points = self.space_point2virtual_blocks[i](points, virtual)
            space = torch.cat([points, virtual], dim=1)
            tokens = space.reshape(B, T, M, D).permute(0, 2, 1, 3)
        points = tokens[:, :N]
        return torch.cat([self.flow_head(points), self.vis_conf_head(points)], dim=-1)
