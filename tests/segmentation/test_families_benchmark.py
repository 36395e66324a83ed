"""benchmarks/segmentation_families.py: its flag is the trust verdict's segmentation reason, the
rates and the threshold search give known answers, and one simulated case runs end to end."""
import numpy as np

from benchmarks.segmentation_families import evaluate_case, flag, rates, tune
from dc2core.trust import MIN_GLAND_FRAMES, MIN_SEG_MARGIN, verdict


def _rec(dice, margin, frames):
    return {"dice": dice, "margin": margin, "frames_with_gland_fraction": frames}


def test_flag_is_the_verdicts_segmentation_reason():
    rng = np.random.default_rng(0)
    for _ in range(300):
        margin = None if rng.random() < 0.1 else float(rng.uniform(0.2, 1.0))
        frames = float(rng.uniform(0, 0.4))
        conf = {"margin": margin, "frames_with_gland_fraction": frames}
        reasons = verdict({"segmentation": {"confidence": conf}})["reasons"]
        assert flag(_rec(0.5, margin, frames), MIN_SEG_MARGIN, MIN_GLAND_FRAMES) == any(
            "segmentation" in r for r in reasons)


def test_rates_and_tune_known_answer():
    # low-Dice cases have margins 0.50-0.58, good ones 0.70-0.90: a margin threshold in (0.58, 0.70] separates them
    recs = [_rec(0.3, m, 0.8) for m in (0.50, 0.55, 0.58)] + [_rec(0.95, m, 0.8) for m in (0.70, 0.80, 0.90)]
    r = rates(recs, 0.6, 0.1)
    assert (r["low"], r["low_flagged"], r["good"], r["good_flagged"]) == (3, 3, 3, 0)
    r = rates(recs, 0.85, 0.1)
    assert (r["low_flagged"], r["good_flagged"]) == (3, 2)
    mm, mf = tune(recs)
    assert 0.58 < mm <= 0.70 and mf == MIN_GLAND_FRAMES  # the frames threshold stays unless asked
    assert tune(recs, [0.0, 0.2]) == (mm, 0.0)
    # a case without any gland is always flagged
    assert flag(_rec(0.0, None, 0.0), 0.3, 0.0)
    # gland frames separate when margins do not
    recs = [_rec(0.3, 0.9, f) for f in (0.05, 0.1, 0.2)] + [_rec(0.95, 0.9, f) for f in (0.5, 0.7, 0.9)]
    mm, mf = tune(recs, list(np.round(np.arange(0.0, 0.62, 0.02), 2)))
    assert rates(recs, mm, mf)["sensitivity"] == 1.0 and rates(recs, mm, mf)["false_alarm"] == 0.0
    assert 0.2 < mf <= 0.5


def test_one_case_end_to_end(tmp_path, tiny_config):
    from dc2core.io.manifest import read_manifest
    from dc2core.segmentation import new_segmentation_model, save_segmentation_model
    from dc2core.simulate import simulate_dataset

    simulate_dataset(tmp_path / "d", 1, 1, 3, frames=6, height=48, width=64, appearance="hypo")
    row = read_manifest(tmp_path / "d")[0]
    model = save_segmentation_model(new_segmentation_model(tiny_config, seed=0), tmp_path / "m.safetensors")
    rec = evaluate_case(row, "hypo", str(model), 1.0)
    assert 0.0 <= rec["dice"] <= 1.0 and rec["family"] == "hypo" and rec["frames"] == 6
    assert rec["volume_true_cc"] > 0 and rec["phantom_cc"] > 0 and 0 < rec["true_gland_fraction"] <= 1
    assert rec["seg_reason"] == flag(rec, MIN_SEG_MARGIN, MIN_GLAND_FRAMES)
    # --no-zoom reaches the segmentation: a model trained on much smaller frames zooms unless told not to
    small = new_segmentation_model(tiny_config, seed=0)
    small.provenance["frame_extent_mm"] = [10.0, 14.0]
    small = save_segmentation_model(small, tmp_path / "small.safetensors", provenance=small.provenance)
    assert evaluate_case(row, "hypo", str(small), 1.0)["zoom"]["grid"][0] > tiny_config.size
    assert evaluate_case(row, "hypo", str(small), 1.0, zoom=False)["zoom"] is None


def test_records_of_two_runs_pool_into_one_table(tmp_path, capsys):
    import json

    from benchmarks.segmentation_families import main

    def run(name, dices):
        recs = [{**_rec(d, 0.95 if d > 0.7 else 0.2, 0.8), "family": "classic", "case": f"p{k}", "patient": f"P000{k}",
                 "volume_pred_cc": 20.0, "volume_true_cc": 21.0, "true_gland_fraction": 0.8, "seg_reason": False}
                for k, d in enumerate(dices)]
        p = tmp_path / f"{name}.json"
        p.write_text(json.dumps({"records": recs}))
        return str(p)

    assert main(["--records", run("a", [0.95, 0.9]), run("wide", [0.6, 0.92])]) == 0
    out = capsys.readouterr().out
    assert "| classic | 2 | 0.925 |" in out and "| classic (wide) | 2 | 0.760 |" in out and "| **all** | 4 |" in out
    assert f"| current ({MIN_SEG_MARGIN}, {MIN_GLAND_FRAMES}) | all | 1 / 1 | 0 / 3 |" in out  # the low one, pooled


def test_a_probe_family_brings_its_sweep_kind(tmp_path):
    """As ``dc2 simulate-dataset --probe-family``: the abdominal probe's fan sweep with its reversal;
    a freehand family (wide-lens) leaves the sweep as the default, so its datasets are unchanged."""
    import json

    from benchmarks.segmentation_families import simulate

    dirs = simulate(tmp_path / "a", ["classic"], 1, 3, (6, 6), (48, 64), 1, probe_family="abdominal")
    meta = json.loads((dirs["classic"] / "dataset.json").read_text())
    assert (meta["probe_family"], meta["motion"], meta["reversals"]) == ("abdominal", "fan", 1)
    dirs = simulate(tmp_path / "w", ["classic"], 1, 3, (6, 6), (48, 64), 1, probe_family="wide-lens")
    meta = json.loads((dirs["classic"] / "dataset.json").read_text())
    assert meta["probe_family"] == "wide-lens" and "motion" not in meta and "reversals" not in meta


def test_a_sweep_kind_given_overrides_the_probe_family(tmp_path):
    """``--motion`` / ``--reversals`` of the benchmark: the training probes swept as a fan, and a
    family's own sweep kind replaced, as ``dc2 simulate-dataset --motion --reversals`` does."""
    import json

    from benchmarks.segmentation_families import simulate

    dirs = simulate(tmp_path / "d", ["classic"], 1, 3, (6, 6), (48, 64), 1, motion="fan", reversals=1)
    meta = json.loads((dirs["classic"] / "dataset.json").read_text())
    assert (meta.get("probe_family"), meta["motion"], meta["reversals"]) == (None, "fan", 1)
    dirs = simulate(tmp_path / "a", ["classic"], 1, 3, (6, 6), (48, 64), 1, probe_family="abdominal",
                    motion="freehand", reversals=0)
    meta = json.loads((dirs["classic"] / "dataset.json").read_text())
    assert (meta["probe_family"], meta["motion"], meta["reversals"]) == ("abdominal", "freehand", 0)


def test_probe_settings_given_reach_every_case(tmp_path):
    """``--probe depth_mm=30`` of the benchmark, as ``dc2 simulate-dataset --probe``: every case's
    frames span that depth."""
    import json

    from benchmarks.segmentation_families import simulate
    from dc2core.io import read_sweep
    from dc2core.io.manifest import read_manifest

    dirs = simulate(tmp_path / "d", ["classic"], 2, 3, (6, 6), (48, 64), 1, probe_overrides={"depth_mm": "30"})
    assert json.loads((dirs["classic"] / "dataset.json").read_text())["probe_overrides"] == {"depth_mm": 30.0}
    for row in read_manifest(dirs["classic"]):
        assert json.loads((dirs["classic"] / f"{row['case']}.json").read_text())["probe"]["depth_mm"] == 30.0
        s = read_sweep(row["path"])
        assert s.n_frames == 6 and s.frames.shape[1:] == (48, 64)
