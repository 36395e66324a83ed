"""Learned baseline networks of the paper's Table I (Fig. 3).

Every class is built as ``cls(model_cfg)`` and follows :mod:`dc2core.models.base`:
``forward(x: (B, 1, N, S, S) float32) -> MotionOutput(motion (B, 6), features (B, F))``,
``motion`` in the checkpoint's normalised label units (the mean inter-frame motion of
the segment, paper eq. 1). ``model_cfg`` needs ``n_frames`` (N) and ``size`` (S); the
base channel count is ``width`` if it has one, else ``stem_width``, else 32.

- ``cnn2d`` (Prevost et al. 2018): the two frames stacked as channels of one 2D CNN.
- ``siamese``: one shared-weight 2D encoder applied to each frame, features concatenated.
- ``multibranch``: two 2D encoders of the same structure but separate weights.
- ``convlstm`` (after Luo et al. 2021): a shared 2D encoder per frame, a ConvLSTM over
  the N feature maps, the last hidden state pooled into the head.

The three two-frame networks need N = 2 (``REQUIRED_N``); they raise ``ValueError`` otherwise.
"""
from __future__ import annotations

import torch
from torch import nn

from .base import MotionOutput

__all__ = ["BASELINES", "CNN2D", "SharedSiamese", "MultiBranch", "ConvLSTMNet", "Encoder2D", "ConvLSTMCell"]


def _width(cfg) -> int:
    w = getattr(cfg, "width", None) or getattr(cfg, "stem_width", None) or 32
    if int(w) < 1:
        raise ValueError(f"width must be a positive channel count, got {w!r}")
    return int(w)


def _check_input(x: torch.Tensor, n: int, s: int) -> None:
    if x.ndim != 5 or x.shape[1] != 1 or x.shape[2] != n or x.shape[3] != s or x.shape[4] != s:
        raise ValueError(f"expected input (B, 1, {n}, {s}, {s}), got {tuple(x.shape)}")


def _conv_bn(cin: int, cout: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _Block(nn.Module):
    """Residual basic block (two 3x3 convolutions), stride 2 with a projection shortcut."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.a = _conv_bn(cin, cout, stride)
        self.b = nn.Sequential(nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout))
        self.skip = nn.Identity() if (cin == cout and stride == 1) else nn.Sequential(
            nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        return torch.relu(self.b(self.a(x)) + self.skip(x))


class Encoder2D(nn.Module):
    """2D residual encoder: stem (stride 2) then ``stages`` blocks of stride 2, doubling channels.

    (B, cin, S, S) -> (B, width * 2^(stages-1), S / 2^(stages+1), ...) feature map;
    ``out_channels`` gives the channel count.
    """

    def __init__(self, cin: int, width: int, stages: int = 3):
        super().__init__()
        layers = [_conv_bn(cin, width, 2, k=5)]
        c = width
        for i in range(stages):
            cout = width * 2 ** i
            layers.append(_Block(c, cout, 2))
            c = cout
        self.net = nn.Sequential(*layers)
        self.out_channels = c

    def forward(self, x):
        return self.net(x)


def _pool(f: torch.Tensor) -> torch.Tensor:
    return f.mean(dim=(-2, -1))


class _TwoFrame(nn.Module):
    REQUIRED_N = 2

    def __init__(self, model_cfg):
        super().__init__()
        self.n, self.s = int(model_cfg.n_frames), int(model_cfg.size)
        if self.n != 2:
            raise ValueError(f"{type(self).__name__} is a two-frame network: n_frames must be 2, got {self.n}")
        self.width = _width(model_cfg)


class CNN2D(_TwoFrame):
    """Prevost et al.: both frames as two input channels of a single 2D CNN."""

    def __init__(self, model_cfg):
        super().__init__(model_cfg)
        self.encoder = Encoder2D(2, self.width, stages=4)
        self.head = nn.Linear(self.encoder.out_channels, 6)

    def forward(self, x: torch.Tensor) -> MotionOutput:
        _check_input(x, self.n, self.s)
        f = _pool(self.encoder(x[:, 0]))
        return MotionOutput(self.head(f), f)


class SharedSiamese(_TwoFrame):
    """One encoder with shared weights per frame; pooled features concatenated, then an MLP."""

    def __init__(self, model_cfg):
        super().__init__(model_cfg)
        self.encoder = Encoder2D(1, self.width, stages=4)
        c = self.encoder.out_channels
        self.head = nn.Sequential(nn.Linear(2 * c, c), nn.ReLU(inplace=True), nn.Linear(c, 6))

    def forward(self, x: torch.Tensor) -> MotionOutput:
        _check_input(x, self.n, self.s)
        b = x.shape[0]
        f = _pool(self.encoder(x[:, 0].reshape(b * 2, 1, self.s, self.s)))  # (B*2, C), frame-minor
        f = f.reshape(b, -1)  # [frame 0 features, frame 1 features]
        return MotionOutput(self.head(f), f)


class MultiBranch(_TwoFrame):
    """Two encoders of the same structure with separate weights (separate gradients)."""

    def __init__(self, model_cfg):
        super().__init__(model_cfg)
        self.branches = nn.ModuleList([Encoder2D(1, self.width, stages=4) for _ in range(2)])
        c = self.branches[0].out_channels
        self.head = nn.Sequential(nn.Linear(2 * c, c), nn.ReLU(inplace=True), nn.Linear(c, 6))

    def forward(self, x: torch.Tensor) -> MotionOutput:
        _check_input(x, self.n, self.s)
        f = torch.cat([_pool(enc(x[:, :, k])) for k, enc in enumerate(self.branches)], dim=1)
        return MotionOutput(self.head(f), f)


class ConvLSTMCell(nn.Module):
    """Convolutional LSTM cell (Shi et al. 2015): gates from a 3x3 conv of [input, hidden]."""

    def __init__(self, cin: int, hidden: int):
        super().__init__()
        self.hidden = hidden
        self.gates = nn.Conv2d(cin + hidden, 4 * hidden, 3, 1, 1)

    def forward(self, x, state):
        h, c = state
        i, f, o, g = self.gates(torch.cat([x, h], dim=1)).chunk(4, dim=1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        return h, c


class ConvLSTMNet(nn.Module):
    """After Luo et al.: shared 2D encoder per frame -> ConvLSTM over N frames -> head.

    Any N >= 2. The last hidden state, average-pooled, is the feature vector.
    """

    def __init__(self, model_cfg):
        super().__init__()
        self.n, self.s = int(model_cfg.n_frames), int(model_cfg.size)
        if self.n < 2:
            raise ValueError(f"ConvLSTMNet needs n_frames >= 2, got {self.n}")
        w = _width(model_cfg)
        self.encoder = Encoder2D(1, w, stages=3)
        c = self.encoder.out_channels
        self.lstm = ConvLSTMCell(c, c)
        self.head = nn.Sequential(nn.Linear(c, c), nn.ReLU(inplace=True), nn.Linear(c, 6))

    def forward(self, x: torch.Tensor) -> MotionOutput:
        _check_input(x, self.n, self.s)
        b = x.shape[0]
        maps = self.encoder(x[:, 0].reshape(b * self.n, 1, self.s, self.s))
        maps = maps.reshape(b, self.n, *maps.shape[1:])
        h = maps.new_zeros((b, self.lstm.hidden) + tuple(maps.shape[-2:]))
        state = (h, h.clone())
        for t in range(self.n):
            state = self.lstm(maps[:, t], state)
        f = _pool(state[0])
        return MotionOutput(self.head(f), f)


BASELINES = {"cnn2d": CNN2D, "siamese": SharedSiamese, "multibranch": MultiBranch, "convlstm": ConvLSTMNet}
