"""Feature encoder (CoTracker3 ``fnet``): per-frame CNN, stride 4, 128 channels, plus the pyramid."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class ResidualBlock(nn.Module):
    """Two 3x3 conv + instance-norm + ReLU stages with a (strided) 1x1 shortcut."""

    def __init__(self, in_planes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, kernel_size=3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, padding=1)
        self.norm1 = nn.InstanceNorm2d(planes)
        self.norm2 = nn.InstanceNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_planes, planes, kernel_size=1, stride=stride),
                nn.InstanceNorm2d(planes),
            )

    def forward(self, x: Tensor) -> Tensor:
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


class BasicEncoder(nn.Module):
    """Multi-scale CNN mapping (B, 3, H, W) in [-1, 1] to raw features (B, 128, H/4, W/4)."""

    def __init__(self, input_dim: int = 3, output_dim: int = 128, stride: int = 4) -> None:
        super().__init__()
        self.stride = stride
        half = output_dim // 2
        self.conv1 = nn.Conv2d(input_dim, half, kernel_size=7, stride=2, padding=3)
        self.norm1 = nn.InstanceNorm2d(half)
        self.layer1 = self._make_layer(half, half, 1)
        self.layer2 = self._make_layer(half, output_dim // 4 * 3, 2)
        self.layer3 = self._make_layer(output_dim // 4 * 3, output_dim, 2)
        self.layer4 = self._make_layer(output_dim, output_dim, 2)
        concat_dim = half + output_dim // 4 * 3 + 2 * output_dim
        self.conv2 = nn.Conv2d(concat_dim, output_dim * 2, kernel_size=3, padding=1)
        self.norm2 = nn.InstanceNorm2d(output_dim * 2)
        self.conv3 = nn.Conv2d(output_dim * 2, output_dim, kernel_size=1)
        self.relu = nn.ReLU(inplace=True)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    @staticmethod
    def _make_layer(in_planes: int, planes: int, stride: int) -> nn.Sequential:
        return nn.Sequential(
            ResidualBlock(in_planes, planes, stride), ResidualBlock(planes, planes, 1)
        )

    def forward(self, x: Tensor) -> Tensor:
        _, _, H, W = x.shape
        x = self.relu(self.norm1(self.conv1(x)))
        a = self.layer1(x)
        b = self.layer2(a)
        c = self.layer3(b)
        d = self.layer4(c)
        size = (H // self.stride, W // self.stride)
        scales = [F.interpolate(f, size, mode="bilinear", align_corners=True) for f in (a, b, c, d)]
        x = self.relu(self.norm2(self.conv2(torch.cat(scales, dim=1))))
        return self.conv3(x)


def l2_normalize(fmaps: Tensor, eps: float = 1e-12) -> Tensor:
    """Normalise (B, C, H, W) features to unit L2 norm over C (eps under the square root).

    The sum runs over a channels-last view, the reference's order of operations.
    """
    f = fmaps.permute(0, 2, 3, 1)
    sq = torch.sum(torch.square(f), dim=-1, keepdim=True)
    return (f / torch.sqrt(torch.clamp_min(sq, eps))).permute(0, 3, 1, 2)


def feature_pyramid(fmaps: Tensor, levels: int) -> list[Tensor]:
    """Average-pool (B, T, C, H, W) features by 2 per level; pooled levels are not re-normalised."""
    B, T, C, H, W = fmaps.shape
    pyramid = [fmaps]
    for _ in range(levels - 1):
        pooled = F.avg_pool2d(pyramid[-1].reshape(B * T, C, *pyramid[-1].shape[-2:]), 2, stride=2)
        pyramid.append(pooled.reshape(B, T, C, *pooled.shape[-2:]))
    return pyramid
