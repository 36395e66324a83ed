"""Shape tables for the learned baseline networks."""
from types import SimpleNamespace

import pytest
import torch

from dc2core.models.base import MotionOutput
from dc2core.models.baseline_nets import BASELINES, ConvLSTMCell


def cfg(n=2, size=32, width=8, **kw):
    return SimpleNamespace(n_frames=n, size=size, width=width, **kw)


# (method, n_frames, size, width, batch, feature size)
CASES = [
    ("cnn2d", 2, 32, 8, 3, 64),
    ("cnn2d", 2, 64, 4, 1, 32),
    ("siamese", 2, 32, 8, 2, 128),
    ("multibranch", 2, 32, 8, 2, 128),
    ("convlstm", 2, 32, 8, 2, 32),
    ("convlstm", 5, 32, 8, 2, 32),
    ("convlstm", 7, 48, 4, 1, 16),
]


@pytest.mark.parametrize("method, n, size, width, batch, feat", CASES)
def test_output_shapes(method, n, size, width, batch, feat):
    torch.manual_seed(0)
    net = BASELINES[method](cfg(n, size, width)).eval()
    with torch.no_grad():
        out = net(torch.randn(batch, 1, n, size, size))
    assert isinstance(out, MotionOutput)
    assert out.motion.shape == (batch, 6) and out.features.shape == (batch, feat)
    assert torch.isfinite(out.motion).all()


@pytest.mark.parametrize("method", sorted(BASELINES))
def test_backward_reaches_every_parameter(method):
    n = 3 if method == "convlstm" else 2
    net = BASELINES[method](cfg(n))
    out = net(torch.randn(2, 1, n, 32, 32))
    (out.motion.square().mean() + out.features.mean()).backward()
    missing = [name for name, p in net.named_parameters() if p.grad is None]
    assert not missing


def test_width_falls_back_to_stem_width():
    net = BASELINES["cnn2d"](SimpleNamespace(n_frames=2, size=32, stem_width=4)).eval()
    assert net(torch.randn(1, 1, 2, 32, 32)).features.shape == (1, 32)


def test_siamese_is_shared_and_multibranch_is_not():
    s = BASELINES["siamese"](cfg())
    m = BASELINES["multibranch"](cfg())
    n_s = sum(p.numel() for p in s.encoder.parameters())
    n_m = sum(p.numel() for p in m.branches.parameters())
    assert n_m == 2 * n_s


def test_siamese_features_follow_frame_order():
    torch.manual_seed(0)
    net = BASELINES["siamese"](cfg()).eval()
    x = torch.randn(1, 1, 2, 32, 32)
    with torch.no_grad():
        f = net(x).features
        g = net(x.flip(2)).features
    half = f.shape[1] // 2
    torch.testing.assert_close(f[:, :half], g[:, half:])


@pytest.mark.parametrize("method, n", [("cnn2d", 3), ("siamese", 7), ("multibranch", 5), ("convlstm", 1)])
def test_wrong_frame_count_raises(method, n):
    with pytest.raises(ValueError, match="n_frames"):
        BASELINES[method](cfg(n))


@pytest.mark.parametrize("shape", [(2, 1, 3, 32, 32), (2, 2, 2, 32, 32), (2, 1, 2, 16, 32), (1, 2, 32, 32)])
def test_wrong_input_shape_raises(shape):
    net = BASELINES["cnn2d"](cfg())
    with pytest.raises(ValueError, match="expected input"):
        net(torch.randn(*shape))


def test_convlstm_cell_keeps_state_shape():
    cell = ConvLSTMCell(4, 6)
    h = torch.zeros(2, 6, 5, 5)
    h2, c2 = cell(torch.randn(2, 4, 5, 5), (h, h))
    assert h2.shape == c2.shape == (2, 6, 5, 5)


def test_two_frame_baselines_get_n_2_from_the_preset():
    from dc2core.config import TWO_FRAME_BASELINES, preset
    from dc2core.models import build_model
    from dc2core.models.baseline_nets import BASELINES

    for name in TWO_FRAME_BASELINES:
        assert getattr(BASELINES[name], "REQUIRED_N", None) == 2
        cfg = preset("small").override(model={"method": name})
        assert cfg.model.n_frames == 2
        build_model(cfg.model)
