"""DC2-Net (paper Sec. III-B, Fig. 2): 3D ResNeXt + attention block + linear head.

``forward(x: (B, 1, N, S, S)) -> MotionOutput(motion (B, 6), features (B, C))``:

1. ``F = ResNeXt3d(x)``: (B, C, t, h, w) features of the last residual stage.
2. Attention (if enabled): ``A = sigmoid(conv(relu(conv(BN(F)))))`` with 1x1x1 convolutions
   C -> C/8 -> 1, a (B, 1, t, h, w) map in (0, 1); ``F <- F * A`` (more weight on the
   regions with informative speckle). Without it the network is the vanilla ResNeXt.
3. ``f = mean_{t,h,w} F``: (B, C) adaptive average pooling (any N, any S >= 16).
4. ``motion = W f + b``: (B, 6) mean inter-frame motion of the segment, normalised units
   (multiply by the checkpoint's ``label_scale`` for mm / degrees).

``features`` is ``f``, used by the margin ranking loss.
"""
from __future__ import annotations

import torch
from torch import nn

from .base import MotionOutput
from .resnext3d import ResNeXt3d


class AttentionBlock(nn.Module):
    """Spatio-temporal attention: (B, C, t, h, w) -> same shape, features times a sigmoid map."""

    def __init__(self, channels: int, reduction: int = 8):
        super().__init__()
        hidden = max(1, channels // reduction)
        self.norm = nn.BatchNorm3d(channels)
        self.conv1 = nn.Conv3d(channels, hidden, 1)
        self.conv2 = nn.Conv3d(hidden, 1, 1)
        nn.init.zeros_(self.conv2.weight)  # starts as a uniform 0.5 map: training begins as plain ResNeXt
        nn.init.zeros_(self.conv2.bias)

    def attention_map(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, t, h, w) -> (B, 1, t, h, w) in (0, 1)."""
        return torch.sigmoid(self.conv2(torch.relu(self.conv1(self.norm(x)))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.attention_map(x)


class DC2Net(nn.Module):
    """The DC2-Net motion network (also DCL-Net / vanilla ResNeXt through ``model_cfg``).

    Args:
        model_cfg: a :class:`dc2core.config.ModelConfig` (N, S, blocks, widths, cardinality,
            attention).
    """

    def __init__(self, model_cfg):
        super().__init__()
        self.n_frames = int(model_cfg.n_frames)
        self.size = int(model_cfg.size)
        self.backbone = ResNeXt3d(n_frames=model_cfg.n_frames, blocks=model_cfg.blocks, widths=model_cfg.widths,
                                  stem_width=model_cfg.stem_width, cardinality=model_cfg.cardinality)
        c = self.backbone.out_channels
        self.attention = AttentionBlock(c) if model_cfg.use_attention else None
        self.pool = nn.AdaptiveAvgPool3d(1)
        self.head = nn.Linear(c, 6)
        nn.init.normal_(self.head.weight, std=0.01)
        nn.init.zeros_(self.head.bias)
        self.feature_dim = c

    def forward(self, x: torch.Tensor) -> MotionOutput:
        if x.ndim != 5 or x.shape[1] != 1:
            raise ValueError(f"input must be (B, 1, N, S, S), got {tuple(x.shape)}")
        f = self.backbone(x)
        if self.attention is not None:
            f = self.attention(f)
        feats = self.pool(f).flatten(1)
        return MotionOutput(motion=self.head(feats), features=feats)
