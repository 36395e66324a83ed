"""An ensemble of segmentation networks (dc2 ensemble-segmentation): the mean of its members'
probabilities, a file that loads, predicts, exports to ONNX and keeps its members' provenance;
unfit members, fine-tuning it and clobbering files are refused."""
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dc2core.cli import main  # noqa: E402
from dc2core.errors import ModelError  # noqa: E402
from dc2core.segmentation import SegConfig, load_segmentation_model, new_segmentation_model, save_segmentation_model  # noqa: E402
from dc2core.segmentation.model import ensemble_segmentation_models, file_sha256, fine_tuning_start  # noqa: E402
from dc2core.segmentation.predict import predict_frame_probabilities  # noqa: E402
from seg_testlib import disc_sweep  # noqa: E402

CFG = SegConfig(size=32, context=1, channels=(4, 8, 16), strides=(2, 2))


@pytest.fixture()
def members(tmp_path):
    paths = []
    for seed in (1, 2):
        m = new_segmentation_model(CFG, seed=seed)
        with torch.no_grad():  # untrained nets: give the two clearly different outputs
            for p in m.net.parameters():
                p.add_(0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(seed)))
        paths.append(save_segmentation_model(m, tmp_path / f"m{seed}.safetensors", provenance={"seed": seed}))
    return paths


def test_ensemble_averages_its_members_probabilities(members, tmp_path):
    a, b = (load_segmentation_model(p) for p in members)
    ens = ensemble_segmentation_models([a, b])
    assert ens.config.members == 2 and ens.config.size == 32 and ens.n_parameters == 2 * a.n_parameters
    x = torch.rand(3, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        pa, pb, pe = torch.sigmoid(a.net(x)), torch.sigmoid(b.net(x)), torch.sigmoid(ens.net(x))
    assert (pa - pb).abs().max() > 0.05  # the members disagree, so the mean is a real test
    torch.testing.assert_close(pe, (pa + pb) / 2, atol=1e-5, rtol=1e-4)
    # saved and loaded again: the same network, the config says 2 members, the members are named
    path = save_segmentation_model(ens, tmp_path / "ens.safetensors")
    back = load_segmentation_model(path)
    assert back.config == ens.config and back.config.to_dict()["members"] == 2
    with torch.no_grad():
        torch.testing.assert_close(torch.sigmoid(back.net(x)), pe)
    rec = back.provenance["members"]
    assert [r["sha256"] for r in rec] == [file_sha256(p) for p in members] and [r["provenance"]["seed"] for r in rec] == [1, 2]
    # a whole sweep, as the pipeline runs it
    s = disc_sweep(0, t=8)
    pe_sweep = predict_frame_probabilities(back, s, temporal_sigma=0).small
    pa_sweep = predict_frame_probabilities(a, s, temporal_sigma=0).small
    pb_sweep = predict_frame_probabilities(b, s, temporal_sigma=0).small
    np.testing.assert_allclose(pe_sweep, (pa_sweep + pb_sweep) / 2, atol=1e-5)


def test_a_single_networks_header_is_unchanged():
    assert "members" not in CFG.to_dict() and SegConfig.from_dict(CFG.to_dict()).members == 1
    with pytest.raises(ValueError, match="members"):
        SegConfig(members=0)


def test_ensemble_exports_to_onnx_and_runs_the_same(members, tmp_path, monkeypatch):
    pytest.importorskip("onnxruntime")
    from dc2core.onnx_inference import export_model

    monkeypatch.delenv("DC2_BACKEND", raising=False)
    path = save_segmentation_model(ensemble_segmentation_models([load_segmentation_model(p) for p in members]),
                                   tmp_path / "ens.safetensors")
    export_model(path)
    ort = load_segmentation_model(path, backend="auto")
    assert ort.backend == "onnxruntime"
    s = disc_sweep(1, t=8)
    np.testing.assert_allclose(predict_frame_probabilities(ort, s).small,
                               predict_frame_probabilities(load_segmentation_model(path), s).small, atol=1e-5)


def test_unfit_members_and_fine_tuning_an_ensemble_are_refused(members, tmp_path):
    a = load_segmentation_model(members[0])
    with pytest.raises(ModelError, match="at least two"):
        ensemble_segmentation_models([a])
    other = new_segmentation_model(SegConfig(size=32, context=0, channels=(4, 8, 16), strides=(2, 2)))
    with pytest.raises(ModelError, match="context 0 against 1"):
        ensemble_segmentation_models([a, other])
    ens = ensemble_segmentation_models([a, load_segmentation_model(members[1])])
    with pytest.raises(ModelError, match="itself an ensemble"):
        ensemble_segmentation_models([ens, a])
    path = save_segmentation_model(ens, tmp_path / "ens.safetensors")
    with pytest.raises(ModelError, match="ensemble of 2 networks"):
        fine_tuning_start(path)
    from dc2core.segmentation.train import train_on_sweeps

    with pytest.raises(ValueError, match="train the members apart"):
        train_on_sweeps([("p", disc_sweep(0))], [], [], tmp_path / "run", config=SegConfig(members=2))
    assert not (tmp_path / "run").exists()


def test_cli_writes_the_ensemble_and_refuses_to_clobber(members, tmp_path, capsys):
    out = tmp_path / "ens.safetensors"
    assert main(["ensemble-segmentation", *map(str, members), "--out", str(out)]) == 0
    assert "an ensemble of 2 networks" in capsys.readouterr().out
    assert load_segmentation_model(out).config.members == 2
    before = out.read_bytes()
    assert main(["ensemble-segmentation", *map(str, members), "--out", str(out)]) == 2
    assert "exists already" in capsys.readouterr().err and out.read_bytes() == before
    assert main(["ensemble-segmentation", *map(str, members), "--out", str(members[0]), "--overwrite"]) == 2
    assert "one of the members" in capsys.readouterr().err
    assert main(["ensemble-segmentation", str(members[0]), str(tmp_path / "missing.safetensors"),
                 "--out", str(tmp_path / "e2.safetensors")]) == 2
    assert "missing.safetensors" in capsys.readouterr().err and not (tmp_path / "e2.safetensors").exists()
    assert main(["ensemble-segmentation", *map(str, members), "--out", str(tmp_path / "e.onnx")]) == 2
    assert ".safetensors" in capsys.readouterr().err
    header = json.loads(__import__("dc2core.onnx_inference", fromlist=["x"]).safetensors_header(out)["__metadata__"]["dc2"])
    assert header["config"]["members"] == 2 and len(header["provenance"]["members"]) == 2
