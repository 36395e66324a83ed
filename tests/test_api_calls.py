"""dc2core.reconstruct / compound_sweep called from Python as a pipeline does: frames of any type
handed over as a Sweep, case after case in one process, with the caller's settings kept, and a
user's mistakes refused as DC2Errors. Small simulated sweeps; a tiny untrained model."""
import gc
from pathlib import Path
import weakref

import numpy as np
import pytest

from dc2core import compound_sweep, reconstruct
from dc2core.errors import DC2Error, SweepError
from dc2core.simulate import simulate_sweep
from dc2core.sweep import Sweep


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    from tinymodel import save_tiny_model

    return save_tiny_model(tmp_path_factory.mktemp("model") / "tiny.safetensors", [0.1, 0.1, 0.2, 0.2, 0.1, 0.1])


@pytest.fixture(scope="module")
def sweep():
    return simulate_sweep(5, n_frames=16, height=96, width=128)


def test_a_sweeps_frames_reach_the_pipeline_on_the_b_mode_scale_whatever_their_type(sweep, tiny_model):
    """12-bit, 0..1 float and signed frames handed over as a Sweep are mapped as a file's are (before:
    the network saw 0..4095 and drifted, 0..1 was refused as black, report.json said nothing)."""
    ref = reconstruct(sweep, model=tiny_model, segmentation="none")
    assert ref.report["intensity"] is None
    twelve = reconstruct(sweep.with_(frames=sweep.frames.astype(np.uint16) * 16), model=tiny_model, segmentation="none")
    unit = reconstruct(sweep.with_(frames=sweep.frames.astype(np.float32) / 255), model=tiny_model,
                       segmentation="none")
    assert twelve.report["intensity"]["full_scale"] == [0.0, 4095.0] and unit.report["intensity"] is not None
    np.testing.assert_allclose(unit.poses, ref.poses, atol=1e-4)
    np.testing.assert_allclose(twelve.poses, ref.poses, atol=0.05)  # 255 x 16 / 4095: 0.4 % darker
    assert twelve.volume.image.max() <= 255.0 and any("0..255" in w for w in twelve.report["warnings"])
    with pytest.raises(DC2Error, match="pixel_spacing apply to sweep files"):
        compound_sweep(sweep, pixel_spacing=(0.5, 0.5))  # was dropped without a word


def test_case_after_case_frees_the_callers_garbage_and_keeps_its_torch_threads(sweep):
    import torch

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        compound_sweep(sweep, segmentation="given")
        assert torch.get_num_threads() == 1  # numba's OpenMP layer had moved it to the core count
        frozen = gc.get_freeze_count()

        class Junk:
            pass

        junk = Junk()
        junk.me = junk  # a cycle: only the cyclic collector frees it
        alive = weakref.ref(junk)
        del junk
        compound_sweep(sweep, segmentation="given")
        assert gc.get_freeze_count() == frozen  # gc.freeze() once per process, not per call
        gc.collect()
        assert alive() is None
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("kw", [{"overwrite": "no"}, {"oriented": "false"}, {"evaluate": 2}])
def test_boolean_options_take_booleans_only(sweep, kw):
    with pytest.raises(DC2Error, match="must be True or False"):
        compound_sweep(sweep, **kw)


def test_none_for_a_boolean_option_is_its_default(sweep):
    assert compound_sweep(sweep, oriented=None, segmentation="given").report["compounding"]["oriented"] is True


@pytest.mark.parametrize("make, msg", [
    (lambda s: Sweep(np.full((3, 4, 4), "a"), (0.3, 0.3)), "real numbers"),
    (lambda s: Sweep(s.frames, ("abc", 0.3)), "spacing must be two"),
    (lambda s: Sweep(s.frames, None), "spacing must be two"),
    (lambda s: Sweep(s.frames, s.spacing, poses=[[1, 2], [3]]), "frame poses must be"),
])
def test_bad_sweeps_are_sweep_errors(sweep, make, msg):
    with pytest.raises(SweepError, match=msg):
        make(sweep)


def test_bad_progress_and_an_output_below_a_file_are_refused_up_front(sweep, tmp_path):
    with pytest.raises(DC2Error, match="progress format must be one of"):
        compound_sweep(sweep, progress="loud")
    with pytest.raises(DC2Error, match="progress must be"):
        compound_sweep(sweep, progress=object())
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(DC2Error, match="is a file, not a folder"):
        compound_sweep(sweep, out_dir=tmp_path / "a_file" / "sub")
    rec = compound_sweep(sweep, progress="none", segmentation="given")
    assert rec.volume is not None


def test_probability_masks_are_taken_from_half_and_nan_masks_refused(sweep):
    p = np.where(sweep.masks > 0, 0.8, 0.3).astype(np.float32)  # a network's probabilities
    assert np.array_equal(sweep.with_(masks=p).masks, sweep.masks)  # 0.3 is not the gland (> 0 made it so)
    assert np.array_equal(sweep.with_(masks=sweep.masks * 255).masks, sweep.masks)  # 0 / 255 labelmaps as before
    with pytest.raises(SweepError, match="NaN"):
        sweep.with_(masks=np.full(sweep.frames.shape, np.nan, np.float32))


def test_a_missing_gpu_is_said_as_such_not_blamed_on_the_model_file():
    import torch

    from dc2core import load_estimator
    from dc2core.errors import DeviceError

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    with pytest.raises(DeviceError, match="no CUDA device") as e:
        load_estimator(None, device="cuda")
    assert ".json" not in str(e.value)  # the bundled estimator's file is not named as if it were broken


def test_the_surface_is_there_without_an_output_folder(sweep, tmp_path):
    from dc2core.surface import surface_summary

    rec = compound_sweep(sweep, segmentation="given")
    s = surface_summary(rec.surface())
    assert s["volume_cc"] == pytest.approx(rec.report["prostate_volume_cc"], rel=0.05)
    written = compound_sweep(sweep, segmentation="given", out_dir=tmp_path / "o").report["surface"]
    assert written == s  # the same mesh as the file's
    assert compound_sweep(sweep, segmentation="none").surface() is None


def test_bundled_models_named_as_the_docs_write_them_work_from_any_folder(sweep, tmp_path, monkeypatch):
    """`--model dc2core/weights/NAME` (paths relative to the repository's root, as the docs write
    them) means the installed file from any folder; a path that names nothing bundled stays missing."""
    import json
    import subprocess
    import sys

    from dc2core.checkpoint import BUNDLED, bundled_fallback
    from dc2core.io import write_plus_metafile

    monkeypatch.chdir(tmp_path)  # not the repository's root
    assert bundled_fallback("dc2core/weights/speckle_net.json") == BUNDLED.parent / "speckle_net.json"
    assert bundled_fallback("dc2net_small.safetensors") == BUNDLED
    assert bundled_fallback("elsewhere/x.json") == Path("elsewhere/x.json")
    assert bundled_fallback("my_runs/weights/speckle_net.json") == Path("my_runs/weights/speckle_net.json")
    write_plus_metafile(sweep, tmp_path / "s.igs.mha")
    r = subprocess.run([sys.executable, "-m", "dc2core", "reconstruct", "s.igs.mha", "--out", "o", "--no-segmentation",
                        "--model", "dc2core/weights/dc2net_small_registered.json"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    est = json.loads((tmp_path / "o" / "report.json").read_text())["motion_estimator"]
    assert est["kind"] == "registered" and est["bundled"]


def test_a_sweep_whose_spacing_is_in_another_unit_is_doubtful(sweep):
    """A spacing a thousand times too large (micrometres taken for mm) makes the 96-row field tens of
    metres deep: said in the warnings, and doubtful (a file with such a spacing is refused as a
    placeholder; a Sweep made in Python was taken as it was)."""
    s = sweep.with_(spacing=(sweep.spacing[0] * 1000, sweep.spacing[1] * 1000))
    rec = compound_sweep(s, segmentation="given", max_memory_gb=64, voxel_mm=200.0)
    assert any("check that spacing= is in millimetres per pixel" in w for w in rec.report["warnings"])
    assert rec.report["trust"]["verdict"] == "doubtful"
    assert any(r.startswith("implausible pixel size") for r in rec.report["trust"]["reasons"])
