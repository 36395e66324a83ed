"""ONNX Runtime inference (dc2core/onnx_inference.py): the exports agree with the torch networks,
stale or damaged exports are never used silently wrong, the bundled exports match their weights,
and `dc2 reconstruct` on a CPU runs without importing torch."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from dc2core.checkpoint import BUNDLED, OnnxMotionModel, load_inference_model, load_motion_model
from dc2core.errors import DC2Error, ModelError
from dc2core.onnx_inference import export_model, onnx_companion, open_session, wants_onnx


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    from tinymodel import save_tiny_model

    d = tmp_path_factory.mktemp("onnx-model")
    path = save_tiny_model(d / "tiny.safetensors", [0.1, 0.1, 0.2, 0.2, 0.1, 0.1])
    export_model(path)
    return path


@pytest.fixture(scope="module")
def tiny_seg(tmp_path_factory):
    from dc2core.segmentation import SegConfig, new_segmentation_model, save_segmentation_model

    d = tmp_path_factory.mktemp("onnx-seg")
    cfg = SegConfig(size=32, context=1, channels=(4, 8, 16), strides=(2, 2))
    path = save_segmentation_model(new_segmentation_model(cfg, seed=1), d / "seg.safetensors")
    export_model(path)
    return path


def _windows(model, b=5, seed=0):
    return np.random.default_rng(seed).random((b, 1, model.n_frames, model.size, model.size), dtype=np.float32)


def test_motion_export_predicts_as_torch(tiny_model, monkeypatch):
    monkeypatch.delenv("DC2_BACKEND", raising=False)
    onnx_model = load_inference_model(tiny_model, device="cpu")
    torch_model = load_motion_model(tiny_model)
    assert isinstance(onnx_model, OnnxMotionModel) and onnx_model.backend == "onnxruntime"
    x = _windows(torch_model)
    np.testing.assert_allclose(onnx_model.predict(x), torch_model.predict(x), atol=1e-5, rtol=1e-4)
    assert onnx_model.training_data == torch_model.training_data and onnx_model.n_frames == torch_model.n_frames
    with pytest.raises(ModelError, match=r"takes \(B, 1, 4, 32, 32\)"):
        onnx_model.predict(x[:, :, :3])


def test_backend_choice(tiny_model, monkeypatch):
    monkeypatch.setenv("DC2_BACKEND", "torch")
    assert load_inference_model(tiny_model, device="cpu").backend == "torch"
    monkeypatch.setenv("DC2_BACKEND", "bogus")
    with pytest.raises(DC2Error, match="DC2_BACKEND must be one of"):
        load_inference_model(tiny_model, device="cpu")
    monkeypatch.setenv("DC2_BACKEND", "onnx")
    with pytest.raises(DC2Error, match="CPU only"):
        wants_onnx("cuda")
    monkeypatch.setenv("DC2_BACKEND", "auto")
    assert not wants_onnx("cuda:0") and wants_onnx("cpu")


def test_stale_export_is_not_used(tiny_model, tmp_path, monkeypatch):
    """Weights retrained after the export: the export no longer matches, torch runs, and the
    estimator's description says why; with DC2_BACKEND=onnx it is an error naming the file."""
    from dc2core.estimators import load_estimator
    from tinymodel import save_tiny_model

    monkeypatch.delenv("DC2_BACKEND", raising=False)
    path = tmp_path / "m.safetensors"
    shutil.copy(tiny_model, path)
    shutil.copy(onnx_companion(tiny_model), onnx_companion(path))
    assert load_inference_model(path, device="cpu").backend == "onnxruntime"
    save_tiny_model(path, [0.2, 0.1, 0.2, 0.2, 0.1, 0.1])  # other weights (label scale) under the same name
    est = load_estimator(path, device="cpu")
    d = est.describe()
    assert d["backend"] == "torch" and "exported from other weights" in d["backend_note"]
    monkeypatch.setenv("DC2_BACKEND", "onnx")
    with pytest.raises(ModelError, match="m.safetensors") as e:
        load_inference_model(path, device="cpu")
    assert "exported from other weights" in str(e.value)


def test_damaged_export_is_an_error(tiny_model, tmp_path, monkeypatch):
    monkeypatch.delenv("DC2_BACKEND", raising=False)
    path = tmp_path / "m.safetensors"
    shutil.copy(tiny_model, path)
    onnx_companion(path).write_bytes(b"not an onnx file")
    with pytest.raises(ModelError, match=r"m\.onnx.*not a readable ONNX export"):
        load_inference_model(path, device="cpu")


def test_segmentation_export_predicts_as_torch(tiny_seg, monkeypatch):
    from dc2core.segmentation import load_segmentation_model
    from dc2core.segmentation.predict import predict_frame_probabilities
    from dc2core.simulate import simulate_sweep

    monkeypatch.delenv("DC2_BACKEND", raising=False)
    sweep = simulate_sweep(3, n_frames=6, height=48, width=64)
    o = load_segmentation_model(tiny_seg, backend="auto")
    t = load_segmentation_model(tiny_seg)
    assert o.backend == "onnxruntime" and o.net is None and t.backend == "torch"
    assert o.n_parameters == t.n_parameters
    po = predict_frame_probabilities(o, sweep, batch_size=4, threads=1)
    pt = predict_frame_probabilities(t, sweep, batch_size=4)
    np.testing.assert_allclose(po.small, pt.small, atol=2e-5)
    with pytest.raises(ValueError, match="backend"):
        load_segmentation_model(tiny_seg, backend="tensorflow")


def test_bundled_exports_match_their_weights(monkeypatch):
    """Retraining a bundled network without `dc2 export-onnx` again fails here, not silently slower;
    and the shipped exports give the torch networks' outputs (docs/model.md: 1e-6 mm/deg, 5e-5 logits)."""
    import torch

    from dc2core.segmentation import load_segmentation_model
    from dc2core.segmentation.model import BUNDLED as SEG

    monkeypatch.delenv("DC2_BACKEND", raising=False)
    for weights in (BUNDLED, SEG):
        sess, why = open_session(weights, threads=1)
        assert sess is not None, why
    x = _windows(load_motion_model(), b=8, seed=1)
    np.testing.assert_allclose(load_inference_model(device="cpu").predict(x), load_motion_model().predict(x),
                               atol=1e-6, rtol=0)
    seg_t, seg_o = load_segmentation_model(), load_segmentation_model(backend="auto")
    c = seg_t.config
    xs = np.random.default_rng(2).random((8, c.in_channels, c.size, c.size), dtype=np.float32)
    with torch.inference_mode():
        ref = seg_t.net(torch.from_numpy(xs)).numpy()
    np.testing.assert_allclose(seg_o.onnx.run(xs), ref, atol=5e-5, rtol=0)  # logits up to ~13: float32


def test_export_cli_refuses_existing_and_foreign(tiny_model, tmp_path):
    path = tmp_path / "m.safetensors"
    shutil.copy(tiny_model, path)

    def dc2(*args):
        return subprocess.run([sys.executable, "-m", "dc2core", "export-onnx", *map(str, args)],
                              capture_output=True, text=True, timeout=300)

    r = dc2(path)
    assert r.returncode == 0 and onnx_companion(path).is_file(), r.stderr
    r = dc2(path)
    assert r.returncode == 2 and "m.onnx" in r.stderr and "exists" in r.stderr
    foreign = tmp_path / "x.safetensors"
    foreign.write_bytes(b"\x00" * 4)
    r = dc2(foreign)
    assert r.returncode == 2 and "x.safetensors" in r.stderr and "not a readable safetensors" in r.stderr


def test_reconstruct_on_cpu_never_imports_torch(tmp_path):
    """The bundled default estimator and segmentation, on a small simulated sweep, in a fresh
    process with the product's defaults: ONNX Runtime runs both networks and torch stays out."""
    from dc2core.io import write_plus_metafile
    from dc2core.simulate import simulate_sweep

    src = tmp_path / "case.igs.mha"
    write_plus_metafile(simulate_sweep(4, n_frames=14, height=96, width=128), src)
    code = ("import sys, dc2core; dc2core.reconstruct(sys.argv[1], out_dir=sys.argv[2]); "
            "print('torch' in sys.modules)")
    env = {k: v for k, v in __import__("os").environ.items() if k != "DC2_BACKEND"}
    r = subprocess.run([sys.executable, "-c", code, str(src), str(tmp_path / "out")], capture_output=True, text=True,
                       timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "False"
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["motion_estimator"]["base"]["backend"] == "onnxruntime"
    assert report["segmentation"]["model"]["backend"] == "onnxruntime"


def test_long_sweep_runs_through_torch(tiny_model, monkeypatch):
    """Past TORCH_PAYS_WINDOWS windows the estimator loads the torch network once and runs it
    (its kernels are faster for this 3-D network); the motion is the same, and describe() says
    which ran and why. DC2_BACKEND=onnx keeps ONNX Runtime."""
    from dc2core.estimators import learned, load_estimator
    from dc2core.simulate import simulate_sweep

    monkeypatch.delenv("DC2_BACKEND", raising=False)
    sweep = simulate_sweep(2, n_frames=14, height=48, width=64).with_(poses=None)
    est = load_estimator(tiny_model, device="cpu")
    short = est.predict(sweep)
    assert est.describe()["backend"] == "onnxruntime"
    monkeypatch.setattr(learned, "TORCH_PAYS_WINDOWS", 5)  # 11 windows of 4 frames
    long = est.predict(sweep)
    d = est.describe()
    assert d["backend"] == "torch" and "11 windows" in d["backend_note"]
    np.testing.assert_allclose(long.params, short.params, atol=1e-5)
    monkeypatch.setenv("DC2_BACKEND", "onnx")
    est.predict(sweep)
    assert est.describe()["backend"] == "onnxruntime"
