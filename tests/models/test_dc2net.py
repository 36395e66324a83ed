"""Shape tables, switches and bad arguments of the DC2-Net family."""
import pytest
import torch

from dc2core.config import ModelConfig, preset
from dc2core.errors import ModelError
from dc2core.models import build_model, count_parameters
from dc2core.models.base import MotionOutput
from dc2core.models.baseline_nets import BASELINES
from dc2core.models.resnext3d import temporal_strides

TINY = dict(blocks=(1, 1, 1, 1), widths=(16, 32, 64, 128), stem_width=8, cardinality=8)


@pytest.mark.parametrize("n", range(2, 11))
@pytest.mark.parametrize("s,b", [(32, 1), (48, 3)])
def test_shape_table(n, s, b):
    net = build_model(ModelConfig(n_frames=n, size=s, **TINY)).eval()
    with torch.no_grad():
        out = net(torch.randn(b, 1, n, s, s))
    assert isinstance(out, MotionOutput)
    assert out.motion.shape == (b, 6) and out.features.shape == (b, 256)
    assert torch.isfinite(out.motion).all()


@pytest.mark.parametrize("n,expected", [(2, [1, 1, 1, 1]), (7, [2, 2, 1, 1]), (10, [2, 2, 1, 1]), (16, [2, 2, 2, 1])])
def test_temporal_strides_keep_two_samples(n, expected):
    assert temporal_strides(n, 4) == expected


def test_channels_last_gives_the_same_output():
    torch.manual_seed(0)
    net = build_model(ModelConfig(n_frames=5, size=32, **TINY)).eval()
    x = torch.randn(2, 1, 5, 32, 32)
    with torch.no_grad():
        a = net(x).motion
        net = net.to(memory_format=torch.channels_last_3d)
        b = net(x.contiguous(memory_format=torch.channels_last_3d)).motion
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_method_switches():
    assert build_model(ModelConfig(method="dc2net", **TINY)).attention is not None
    assert build_model(ModelConfig(method="dclnet", **TINY)).attention is not None
    assert build_model(ModelConfig(method="resnext", **TINY)).attention is None
    assert build_model(ModelConfig(method="dc2net", attention=False, **TINY)).attention is None
    n2 = ModelConfig(method="cnn3d_n2", n_frames=7, **TINY)
    assert n2.n_frames == 2 and build_model(n2).n_frames == 2


def test_unknown_method_is_a_model_error_listing_known_ones():
    with pytest.raises(ModelError, match="dc2net"):
        build_model(ModelConfig(method="no_such_net", **TINY))


def test_paper_preset_parameter_count():
    n = count_parameters(build_model(preset("paper").model))
    assert 25.5e6 < n < 27.5e6  # 3D ResNeXt-50 32x4d + attention + head: 26.36 M


def test_attention_map_range_and_gradient_flow():
    net = build_model(ModelConfig(n_frames=4, size=32, **TINY))
    x = torch.randn(3, 1, 4, 32, 32)
    feats = net.backbone(x)
    a = net.attention.attention_map(feats)
    assert a.shape == (3, 1) + feats.shape[2:] and ((a > 0) & (a < 1)).all()
    net(x).motion.sum().backward()
    assert net.attention.conv2.weight.grad is not None


@pytest.mark.parametrize("shape", [(2, 5, 32, 32), (2, 2, 5, 32, 32)])
def test_bad_input_shape_raises(shape):
    net = build_model(ModelConfig(n_frames=5, size=32, **TINY))
    with pytest.raises(ValueError, match="B, 1, N, S, S"):
        net(torch.randn(*shape))


@pytest.mark.parametrize("kw", [{"n_frames": 1}, {"size": 8}, {"blocks": (1, 1)}, {"cardinality": 7},
                                {"blocks": (0, 1, 1, 1)}, {"method": ""}])
def test_bad_model_config_raises(kw):
    with pytest.raises(ValueError):
        ModelConfig(**{**TINY, **kw})


def test_build_model_reaches_the_baselines():
    name = sorted(BASELINES)[0]
    net = build_model(ModelConfig(method=name, n_frames=2, size=32, **TINY))
    out = net(torch.randn(2, 1, 2, 32, 32))
    assert out.motion.shape == (2, 6)
