"""The segmentation network in plain torch: MONAI's residual 2D ``UNet``, without importing MONAI.

``import monai`` loads MONAI's data, transforms and apps packages (scipy.signal, matplotlib, ...):
about 2 s on the project's 2-vCPU machine, more than the whole segmentation of a 100-frame sweep
takes. :class:`ResUNet2D` builds the same network as

    monai.networks.nets.UNet(spatial_dims=2, in_channels, out_channels, channels, strides,
                             num_res_units, norm="batch")   # act PReLU, ordering "NDA", dropout 0

with the same module tree, so its ``state_dict`` has the same keys, shapes and meaning (a MONAI
checkpoint loads with ``strict=True``), the same forward pass, and the same parameter
initialisation order. ``tests/segmentation/test_unet.py`` checks the keys and the outputs against
MONAI itself.

Structure, recursively from the top (``c`` = channels[0], ``s`` = strides[0])::

    Sequential(down: Residual(in -> c, stride s),
               Skip(cat[x, sub(x)]): sub = the next level, or at the bottom Residual(c -> c', stride 1),
               up: Sequential(ConvT(2c or c + c' -> out, stride s) + NDA, Residual(out -> out, stride 1)))

Each ``Residual`` is ``num_res_units`` conv (3x3) + NDA units plus a residual path (a 3x3 strided
conv when striding, a 1x1 conv when only the channels change, else identity); the top level's
last unit is a bare convolution (the logits).
"""
from __future__ import annotations

from collections import OrderedDict

from torch import nn

import torch

__all__ = ["ResUNet2D", "SegEnsemble"]


def _nda(channels: int) -> nn.Sequential:
    """MONAI's ADN with ordering "NDA": batch norm, dropout (p = 0), PReLU (one parameter)."""
    return nn.Sequential(OrderedDict(N=nn.BatchNorm2d(channels), D=nn.Dropout(0.0), A=nn.PReLU()))


class _Conv(nn.Sequential):
    """``conv`` (3x3, 'same' padding; transposed: output_padding = stride - 1) then ``adn``."""

    def __init__(self, cin: int, cout: int, stride: int, *, transposed: bool = False, conv_only: bool = False):
        super().__init__()
        if transposed:
            conv = nn.ConvTranspose2d(cin, cout, 3, stride=stride, padding=1, output_padding=stride - 1)
        else:
            conv = nn.Conv2d(cin, cout, 3, stride=stride, padding=1)
        self.add_module("conv", conv)
        if not conv_only:
            self.add_module("adn", _nda(cout))


class _Residual(nn.Module):
    """MONAI's ResidualUnit: ``conv`` (``subunits`` _Conv) + ``residual``(x)."""

    def __init__(self, cin: int, cout: int, stride: int, subunits: int, *, last_conv_only: bool = False):
        super().__init__()
        self.conv = nn.Sequential()
        c = cin
        for k in range(max(1, subunits)):
            self.conv.add_module(f"unit{k}", _Conv(c, cout, stride if k == 0 else 1,
                                                   conv_only=last_conv_only and k == max(1, subunits) - 1))
            c = cout
        self.residual = nn.Identity()
        if stride != 1 or cin != cout:
            self.residual = (nn.Conv2d(cin, cout, 3, stride, 1) if stride != 1 else nn.Conv2d(cin, cout, 1, 1, 0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        res = self.residual(x)
        return self.conv(x) + res


class _Skip(nn.Module):
    def __init__(self, submodule: nn.Module):
        super().__init__()
        self.submodule = submodule

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x, self.submodule(x)], dim=1)


class ResUNet2D(nn.Module):
    """(B, in_channels, S, S) -> (B, out_channels, S, S); S divisible by the product of ``strides``."""

    def __init__(self, in_channels: int, out_channels: int, channels, strides, num_res_units: int):
        super().__init__()
        channels, strides = tuple(int(c) for c in channels), tuple(int(s) for s in strides)
        if len(channels) < 2 or len(strides) != len(channels) - 1:
            raise ValueError(f"need >= 2 channels and len(strides) == len(channels) - 1, got {channels}, {strides}")
        if num_res_units < 1:
            raise ValueError(f"num_res_units must be >= 1 (the residual UNet), got {num_res_units}")
        n = int(num_res_units)

        def block(cin, cout, chans, strs, top):
            c, s = chans[0], strs[0]
            if len(chans) > 2:
                sub, upc = block(c, c, chans[1:], strs[1:], False), 2 * c
            else:
                sub, upc = _Residual(c, chans[1], 1, n), c + chans[1]
            down = _Residual(cin, c, s, n)  # built in MONAI's order: sub, down, up
            up = nn.Sequential(_Conv(upc, cout, s, transposed=True), _Residual(cout, cout, 1, 1, last_conv_only=top))
            return nn.Sequential(down, _Skip(sub), up)

        self.model = block(int(in_channels), int(out_channels), channels, strides, True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)


class SegEnsemble(nn.Module):
    """Networks of one architecture whose probabilities are averaged: (B, C, S, S) -> (B, 1, S, S),
    the logit of the mean of the members' sigmoids (clamped to 1e-6 .. 1 - 1e-6), so callers that
    apply a sigmoid get the mean probability. ``state_dict`` keys: ``members.K.<ResUNet2D key>``."""

    def __init__(self, members):
        super().__init__()
        self.members = nn.ModuleList(members)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p = torch.stack([torch.sigmoid(m(x)) for m in self.members]).mean(0).clamp(1e-6, 1 - 1e-6)
        return torch.log(p) - torch.log1p(-p)
