"""Motion networks. ``build_model(model_cfg)`` returns an ``nn.Module`` whose
``forward(x: (B, 1, N, S, S))`` returns :class:`dc2core.models.base.MotionOutput`.

Methods: "dc2net", "dclnet", "resnext", "cnn3d_n2" (all :class:`DC2Net` with the switches of
``dc2core.config.METHODS``) and any name in ``dc2core.models.baseline_nets.BASELINES``.
"""
from __future__ import annotations

from ..config import METHODS
from ..errors import ModelError


def build_model(model_cfg):
    """``ModelConfig`` -> freshly initialised network (on CPU, float32)."""
    if model_cfg.method in METHODS:
        from .dc2net import DC2Net

        return DC2Net(model_cfg)
    from .baseline_nets import BASELINES

    if model_cfg.method in BASELINES:
        return BASELINES[model_cfg.method](model_cfg)
    known = sorted(METHODS) + sorted(BASELINES)
    raise ModelError(f"unknown method {model_cfg.method!r}; known methods: {', '.join(known)}")


def count_parameters(net) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)


def use_channels_last(model_cfg, device) -> bool:
    """Whether to run in ``torch.channels_last_3d``: asked for, a 3D (DC2-Net family) net, on CPU."""
    return bool(model_cfg.channels_last) and model_cfg.method in METHODS and getattr(device, "type", device) == "cpu"
