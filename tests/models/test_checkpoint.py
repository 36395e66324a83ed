"""Model files: round trip, refusal of corrupt / foreign / mismatched files, resume state."""
import json

import numpy as np
import pytest
import torch

from dc2core.checkpoint import (BUNDLED, load_motion_model, load_resume_state, read_model_file, save_model,
                                save_resume_state)
from dc2core.config import preset
from dc2core.errors import ModelError
from dc2core.models import build_model

SCALE = [0.1, 0.1, 0.4, 0.3, 0.3, 0.3]


def tiny_config(n=5, s=32):
    return preset("small").override(model={"n_frames": n, "size": s, "widths": (16, 32, 64, 128), "stem_width": 8,
                                           "cardinality": 8})


@pytest.fixture
def model_file(tmp_path):
    cfg = tiny_config()
    torch.manual_seed(0)
    net = build_model(cfg.model)
    path = save_model(tmp_path / "m.safetensors", net, cfg, label_scale=SCALE, training_data={"n_cases": 1},
                      provenance={"epochs": 1})
    return path, net, cfg


def test_round_trip_predicts_the_same(model_file):
    path, net, cfg = model_file
    m = load_motion_model(path)
    assert m.n_frames == 5 and m.size == 32 and m.config == cfg
    np.testing.assert_allclose(m.label_scale, SCALE)
    x = torch.randn(3, 1, 5, 32, 32)
    with torch.no_grad():
        ref = net.eval()(x).motion.numpy() * np.array(SCALE)
    np.testing.assert_allclose(m.predict(x), ref, rtol=1e-4, atol=1e-6)
    meta, _ = read_model_file(path)
    assert meta["motion_convention"] == "inv(F_i)@F_(i+1), sxyz-deg, v1" and meta["provenance"]["epochs"] == 1


def test_wrong_n_or_s_is_refused(model_file):
    path = model_file[0]
    with pytest.raises(ModelError, match="N=5"):
        load_motion_model(path, n_frames=7)
    with pytest.raises(ModelError, match="S=32"):
        load_motion_model(path, size=64)
    with pytest.raises(ModelError, match="windows"):
        load_motion_model(path).predict(np.zeros((1, 1, 7, 32, 32), np.float32))


def test_corrupt_truncated_and_foreign_files_are_refused(model_file, tmp_path):
    path = model_file[0]
    data = path.read_bytes()
    (tmp_path / "trunc.safetensors").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.safetensors").write_bytes(b"\x00" * 100)
    for bad in ("trunc.safetensors", "junk.safetensors", "missing.safetensors"):
        with pytest.raises(ModelError):
            load_motion_model(tmp_path / bad)
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(tmp_path / "foreign.safetensors"))
    with pytest.raises(ModelError, match="not a DC2"):
        load_motion_model(tmp_path / "foreign.safetensors")


def test_weights_that_do_not_fit_the_config_are_refused(model_file, tmp_path):
    path, net, cfg = model_file
    other = tiny_config().override(model={"widths": (8, 16, 32, 64)})
    save_model(tmp_path / "lie.safetensors", net, other, label_scale=SCALE)
    with pytest.raises(ModelError, match="do not fit"):
        load_motion_model(tmp_path / "lie.safetensors")


def test_other_convention_is_refused(model_file, tmp_path):
    from safetensors.torch import load_file, save_file

    meta, _ = read_model_file(model_file[0])
    meta["motion_convention"] = "M_(i+1) inv(M_i), rad"
    save_file(load_file(str(model_file[0])), str(tmp_path / "conv.safetensors"), metadata={"dc2": json.dumps(meta)})
    with pytest.raises(ModelError, match="convention"):
        load_motion_model(tmp_path / "conv.safetensors")


def test_bundled_model_missing_says_how_to_train(monkeypatch, tmp_path):
    import dc2core.checkpoint as ck

    monkeypatch.setattr(ck, "BUNDLED", tmp_path / "none.safetensors")
    with pytest.raises(ModelError, match="dc2 train"):
        ck.load_motion_model(None)
    assert BUNDLED.name == "dc2net_small.safetensors"


def test_bad_label_scale_is_refused(tmp_path):
    cfg = tiny_config()
    with pytest.raises(ModelError):
        save_model(tmp_path / "x.safetensors", build_model(cfg.model), cfg, label_scale=[1, 1, 1, 1, 1, 0])


def test_resume_state_round_trip_weights_only(tmp_path):
    cfg = tiny_config()
    net = build_model(cfg.model)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    net(torch.randn(2, 1, 5, 32, 32)).motion.sum().backward()
    opt.step()
    sched = torch.optim.lr_scheduler.StepLR(opt, 5, 0.9)
    save_resume_state(tmp_path / "last.pt", net=net, optimizer=opt, scheduler=sched, epoch=3, step=7, best=1.5,
                      extra={"label_scale": SCALE})
    st = load_resume_state(tmp_path / "last.pt")
    assert st["epoch"] == 3 and st["step"] == 7 and st["best"] == 1.5 and st["extra"]["label_scale"] == SCALE
    net2 = build_model(cfg.model)
    net2.load_state_dict(st["model"])
    opt2 = torch.optim.Adam(net2.parameters(), lr=1e-3)
    opt2.load_state_dict(st["optimizer"])
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    with pytest.raises(ModelError):
        load_resume_state(tmp_path / "bad.pt")
