"""The plain-torch residual UNet is MONAI's UNet: same state_dict, same outputs, same init; and
loading a segmentation model does not import MONAI."""
from __future__ import annotations

import subprocess
import sys

import pytest

from dc2core.runtime import setup_torch
from dc2core.segmentation.unet import ResUNet2D

torch = setup_torch()

ARCHS = [  # (in_channels, channels, strides, num_res_units)
    (3, (16, 32, 64, 128, 256), (2, 2, 2, 2), 1),  # the bundled model's
    (1, (4, 8, 16), (2, 2), 2),
    (5, (4, 8), (2,), 3),
    (3, (4, 8, 8), (1, 2), 1),  # a stride-1 level: identity or 1x1 residual paths
]


@pytest.mark.parametrize("cin,channels,strides,nres", ARCHS)
def test_same_network_as_monai(cin, channels, strides, nres):
    from monai.networks.nets import UNet

    torch.manual_seed(1)
    ref = UNet(spatial_dims=2, in_channels=cin, out_channels=1, channels=channels, strides=strides,
               num_res_units=nres, norm="batch")
    torch.manual_seed(1)
    net = ResUNet2D(cin, 1, channels, strides, nres)
    a, b = ref.state_dict(), net.state_dict()
    assert list(a) == list(b)
    assert all(a[k].shape == b[k].shape and torch.equal(a[k], b[k]) for k in a)  # same init order
    with torch.no_grad():  # different weights in every layer (incl. the norms' statistics)
        for p in ref.parameters():
            p.add_(torch.randn_like(p) * 0.1)
        for m in ref.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    net.load_state_dict(ref.state_dict(), strict=True)
    x = torch.randn(3, cin, 32, 32)
    ref.eval(), net.eval()
    with torch.no_grad():
        assert torch.equal(ref(x), net(x))
    ref.train(), net.train()
    assert torch.equal(ref(x), net(x))


def test_bad_architecture_is_refused():
    with pytest.raises(ValueError, match="len\\(strides\\)"):
        ResUNet2D(1, 1, (4, 8, 16), (2,), 1)
    with pytest.raises(ValueError, match="num_res_units"):
        ResUNet2D(1, 1, (4, 8), (2,), 0)


def test_loading_the_segmentation_model_does_not_import_monai(tmp_path):
    from dc2core.segmentation import SegConfig, new_segmentation_model, save_segmentation_model

    path = save_segmentation_model(new_segmentation_model(SegConfig(size=32, channels=(4, 8, 16), strides=(2, 2))),
                                   tmp_path / "m.safetensors")
    code = ("import sys; from dc2core.segmentation import load_segmentation_model; "
            f"load_segmentation_model({str(path)!r}); print('monai' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
