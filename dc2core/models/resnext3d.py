"""3D ResNeXt backbone (Xie et al. 2017, in the 3D form of Hara et al. 2018).

Input ``(B, C_in, N, S, S)``: N frames along depth (time), S x S pixels. The stem is a
7x7x7 convolution (spatial stride 2) and a 3x3x3 max-pool; each stage is a stack of
bottleneck blocks ``1x1x1 -> grouped 3x3x3 (cardinality groups) -> 1x1x1`` with an
identity or 1x1x1 projection shortcut; stage ``k`` has grouped width ``widths[k]`` and
outputs ``2 * widths[k]`` channels (ResNeXt-50 32x4d: widths 128, 256, 512, 1024 ->
2048 output channels).

Temporal stride: Hara's network halves the time axis at the max-pool and every stage,
so its fixed-size average pool breaks for N > 8 (as in the public DCL-Net code). Here
each down-sampling point halves time only while at least 4 samples remain
(N = 7: 7 -> 4 -> 2, then kept), so every N from 2 up works and the last features keep
temporal resolution; the pooling at the end is adaptive.
"""
from __future__ import annotations

import torch
from torch import nn


def temporal_strides(n_frames: int, points: int) -> list[int]:
    """Stride along time (1 or 2) at each of ``points`` down-sampling points for N frames."""
    out, t = [], int(n_frames)
    for _ in range(points):
        s = 2 if t >= 4 else 1
        out.append(s)
        t = (t - 1) // s + 1
    return out


class Bottleneck3d(nn.Module):
    """ResNeXt bottleneck: (B, c_in, t, h, w) -> (B, 2 * width, t / st, h / s, w / s)."""

    def __init__(self, c_in: int, width: int, cardinality: int, stride: tuple[int, int, int]):
        super().__init__()
        c_out = 2 * width
        self.conv1 = nn.Conv3d(c_in, width, 1, bias=False)
        self.bn1 = nn.BatchNorm3d(width)
        self.conv2 = nn.Conv3d(width, width, 3, stride=stride, padding=1, groups=cardinality, bias=False)
        self.bn2 = nn.BatchNorm3d(width)
        self.conv3 = nn.Conv3d(width, c_out, 1, bias=False)
        self.bn3 = nn.BatchNorm3d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut = None
        if c_in != c_out or stride != (1, 1, 1):
            self.shortcut = nn.Sequential(nn.Conv3d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm3d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + (x if self.shortcut is None else self.shortcut(x)))


class ResNeXt3d(nn.Module):
    """3D ResNeXt feature extractor: (B, in_channels, N, S, S) -> (B, 2 * widths[-1], t, h, w).

    Args:
        n_frames: N, fixes the temporal strides (see module docstring).
        blocks: blocks per stage, e.g. (3, 4, 6, 3) for ResNeXt-50.
        widths: grouped width per stage, e.g. (128, 256, 512, 1024) for 32x4d.
        stem_width: channels of the stem convolution.
        cardinality: groups of the 3x3x3 convolutions.
        in_channels: input channels (1 for B-mode).
    """

    def __init__(self, *, n_frames: int, blocks, widths, stem_width: int = 64, cardinality: int = 32,
                 in_channels: int = 1):
        super().__init__()
        blocks, widths = list(blocks), list(widths)
        if len(blocks) != len(widths) or not blocks:
            raise ValueError(f"blocks {blocks} and widths {widths} need one entry per stage")
        ts = temporal_strides(n_frames, len(blocks))  # max-pool, then stages 2.. (stage 1 has stride 1)
        self.stem = nn.Sequential(
            nn.Conv3d(in_channels, stem_width, 7, stride=(1, 2, 2), padding=3, bias=False),
            nn.BatchNorm3d(stem_width), nn.ReLU(inplace=True),
            nn.MaxPool3d(3, stride=(ts[0], 2, 2), padding=1))
        stages, c = [], stem_width
        for k, (nb, w) in enumerate(zip(blocks, widths)):
            stride = (1, 1, 1) if k == 0 else (ts[k], 2, 2)
            layers = []
            for b in range(nb):
                layers.append(Bottleneck3d(c, w, cardinality, stride if b == 0 else (1, 1, 1)))
                c = 2 * w
            stages.append(nn.Sequential(*layers))
        self.stages = nn.Sequential(*stages)
        self.out_channels = c
        for m in self.modules():
            if isinstance(m, nn.Conv3d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm3d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        for m in self.modules():  # zero-init the last BN of each residual branch (Goyal et al.)
            if isinstance(m, Bottleneck3d):
                nn.init.zeros_(m.bn3.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(x))
