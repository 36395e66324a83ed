"""Training loop: reproducibility, exact resume, fine-tuning, outputs, the CLI, DDP."""
import csv
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from helpers import cases, sweeps, tiny_config

from dc2core.checkpoint import load_motion_model
from dc2core.errors import DC2Error, ModelError
from dc2core.training.trainer import Trainer, drift_metrics


@pytest.fixture(scope="module")
def data():
    return cases(tiny_config())


def weights(trainer):
    return {k: v.detach().clone() for k, v in trainer.net.state_dict().items()}


def assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)


def test_seeded_run_is_reproducible_and_writes_its_outputs(data, tmp_path):
    cfg = tiny_config(reverse_aug=0.5, intensity_aug=True)
    runs = []
    for name in ("a", "b"):
        tr = Trainer(cfg, *data, tmp_path / name)
        res = tr.fit()
        runs.append(weights(tr))
    assert_same(*runs)
    assert res.epochs_done == 2 and len(res.history) == 2
    for f in ("best.safetensors", "last.safetensors", "last.pt", "metrics.csv", "config.json"):
        assert (tmp_path / "b" / f).is_file(), f
    rows = list(csv.DictReader(open(tmp_path / "b" / "metrics.csv")))
    assert [r["epoch"] for r in rows] == ["1", "2"] and float(rows[0]["val_final_drift_mm"]) >= 0
    m = load_motion_model(tmp_path / "b" / "best.safetensors")
    assert m.n_frames == 4 and m.provenance["machine"] and m.training_data["n_cases"] == 3
    assert rows[1]["lr"] == str(1e-3)


def test_resume_mid_epoch_replays_the_uninterrupted_run(data, tmp_path):
    cfg = tiny_config(epochs=2, checkpoint_every=1, reverse_aug=0.5)
    full = Trainer(cfg, *data, tmp_path / "full")
    full.fit()
    part = Trainer(cfg, *data, tmp_path / "part")
    n_batches = len(part.batcher)
    part.fit(max_steps=n_batches + 1)  # stops inside epoch 2 ("killed"); last.pt holds that step
    resumed = Trainer(cfg, *data, tmp_path / "part", resume=True)
    assert (resumed.epoch, resumed.step) == (1, 1)
    resumed.fit()
    assert_same(weights(full), weights(resumed))
    rows = list(csv.DictReader(open(tmp_path / "part" / "metrics.csv")))
    assert [r["epoch"] for r in rows] == ["1", "2"]


def test_fine_tuning_starts_from_the_init_weights(data, tmp_path):
    cfg = tiny_config(epochs=1)
    first = Trainer(cfg, *data, tmp_path / "a")
    first.fit()
    tuned = Trainer(cfg, *data, tmp_path / "b", init=tmp_path / "a" / "best.safetensors")
    from dc2core.checkpoint import read_model_file

    _, state = read_model_file(tmp_path / "a" / "best.safetensors")
    assert_same(dict(state), weights(tuned))
    np.testing.assert_allclose(tuned.label_scale, first.label_scale)
    other = tiny_config().override(model={"widths": (8, 16, 32, 64)})
    with pytest.raises(ModelError, match="--init"):
        Trainer(other, *data, tmp_path / "c", init=tmp_path / "a" / "best.safetensors")


def test_methods_switch_the_loss_terms(data, tmp_path):
    for method, corr, margin in (("dclnet", True, False), ("resnext", False, False)):
        cfg = tiny_config(epochs=1).override(model={"method": method})
        tr = Trainer(cfg, *data, tmp_path / method)
        assert (tr.loss_fn.w[1] > 0, tr.loss_fn.w[2] > 0) == (corr, margin)
        tr.fit(max_steps=1)


def test_drift_metrics_known_answer():
    true = np.tile(np.eye(4), (3, 1, 1))
    true[:, 2, 3] = [0, 1, 2]  # 2 mm along z
    pred = true.copy()
    pred[-1, 0, 3] = 0.5
    m = drift_metrics(true, pred, (0.5, 0.5), (10, 10))
    assert m["final_drift_mm"] == pytest.approx(0.5) and m["drift_rate_percent"] == pytest.approx(25.0)


def test_refuses_empty_training_set(data, tmp_path):
    with pytest.raises(DC2Error, match="no training"):
        Trainer(tiny_config(), [], data[1], tmp_path / "x")


# -- DDP ---------------------------------------------------------------------------------------

def _ddp_worker(rank, world, port, out):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    import torch.distributed as dist

    from dc2core.training import trainer as tmod

    cfg = tiny_config(epochs=1)
    tr, va = cases(cfg)
    t = tmod.Trainer(cfg, tr, va, out)
    t.fit(max_steps=2)
    torch.save({k: v for k, v in t.net.named_parameters()}, f"{out}/rank{rank}.pt")
    dist.destroy_process_group()


@pytest.mark.slow
def test_ddp_two_cpu_processes_hold_identical_weights(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    torch.multiprocessing.spawn(_ddp_worker, args=(2, port, str(tmp_path)), nprocs=2, join=True)
    a = torch.load(tmp_path / "rank0.pt", weights_only=True)
    b = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert_same(a, b)
    init = Trainer(tiny_config(), *cases(tiny_config()), tmp_path / "fresh")
    assert any(not torch.equal(a[k], v) for k, v in init.net.named_parameters())  # it did train


# -- CLI, kill -9, --resume --------------------------------------------------------------------

def write_plus_dataset(tmp_path):
    from dc2core.io import write_plus_metafile

    lines = ["case,patient,split,path"]
    for k, (s, split) in enumerate(zip(sweeps(3, t=14), ("train", "train", "val"))):
        write_plus_metafile(s, tmp_path / f"s{k}.igs.mha")
        lines.append(f"s{k},p{k},{split},s{k}.igs.mha")
    (tmp_path / "manifest.csv").write_text("\n".join(lines) + "\n")


def cli_dataset(tmp_path, train_extra=""):
    """A tiny PLUS dataset folder and a TOML of a small network for `dc2 train` as a process."""
    data = tmp_path / "data"
    data.mkdir()
    write_plus_dataset(data)
    toml = tmp_path / "t.toml"
    toml.write_text('[model]\nn_frames = 4\nsize = 32\nwidths = [16, 32, 64, 128]\nstem_width = 8\ncardinality = 8\n'
                    '[train]\nbatch_size = 4\ncases_per_batch = 2\n' + train_extra)
    return data, toml


@pytest.mark.slow
def test_cli_train_survives_kill_9_and_resumes(tmp_path):
    data, toml = cli_dataset(tmp_path, "checkpoint_every = 1\n")
    out = tmp_path / "run"
    args = ["-m", "dc2core", "train", "--data", str(data), "--out", str(out), "--config", str(toml), "--epochs", "30",
            "--progress-format", "none", "--threads", "1"]
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    p = subprocess.Popen([sys.executable, *args], env=env, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    while not (out / "last.pt").exists() and time.monotonic() - t0 < 60 and p.poll() is None:
        time.sleep(0.05)
    time.sleep(0.3)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert (out / "last.pt").exists(), p.stderr.read().decode()
    again = subprocess.run([sys.executable, *args[:-6], "--resume", "--epochs", "2", "--progress-format", "none"],
                           env=env, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert [r["epoch"] for r in rows] == ["1", "2"]
    assert load_motion_model(out / "best.safetensors").n_frames == 4
    exists = subprocess.run([sys.executable, *args], env=env, capture_output=True, text=True, timeout=60)
    assert exists.returncode == 2 and "--resume" in exists.stderr


def test_the_head_starts_at_the_training_mean_motion(tmp_path):
    """An untrained network's bias is the linear-motion prior (mean label / label_scale)."""
    import torch

    from dc2core.training.data import mean_label
    from dc2core.training.trainer import Trainer, init_head_bias

    cfg = tiny_config()
    train, val = cases(cfg)
    tr = Trainer(cfg, train, val, tmp_path / "run")
    head = [m for m in tr.net.modules() if isinstance(m, torch.nn.Linear) and m.out_features == 6][-1]
    np.testing.assert_allclose(head.bias.detach().numpy(), mean_label(train) / tr.label_scale, rtol=1e-5, atol=1e-6)
    assert not init_head_bias(torch.nn.Conv1d(1, 1, 1), np.zeros(6))


def test_precise_bn_recomputes_the_statistics_as_plain_means(data, tmp_path):
    import torch

    cfg = tiny_config(precise_bn_batches=3)
    tr = Trainer(cfg, *data, tmp_path / "pbn")
    bns = [m for m in tr.net.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    first = bns[0]
    seen = []
    hook = first.register_forward_hook(lambda mod, inp, out: seen.append(inp[0].detach().double()))
    for m in bns:  # garbage statistics, as a long run of unlucky batches would leave
        m.running_mean.fill_(7.0)
        m.running_var.fill_(0.01)
    assert tr.precise_bn() == 3
    hook.remove()
    dims = [0] + list(range(2, seen[0].ndim))
    want_mean = torch.stack([x.mean(dims) for x in seen]).mean(0)
    torch.testing.assert_close(first.running_mean.double(), want_mean, rtol=1e-5, atol=1e-6)
    want_var = torch.stack([x.var(dims, unbiased=True) for x in seen]).mean(0)
    torch.testing.assert_close(first.running_var.double(), want_var, rtol=1e-4, atol=1e-6)
    assert all(m.momentum == 0.1 for m in bns) and tr.net.training
    # the same statistics whatever came before, and nothing done with precise_bn_batches = 0
    again = [m.running_mean.clone() for m in bns]
    for m in bns:
        m.running_mean.fill_(-3.0)
    tr.precise_bn()
    assert all(torch.equal(a, m.running_mean) for a, m in zip(again, bns))
    off = Trainer(tiny_config(precise_bn_batches=0), *data, tmp_path / "off")
    before = [m.running_mean.clone() for m in off.net.modules() if isinstance(m, torch.nn.BatchNorm3d)]
    assert off.precise_bn() == 0
    assert all(torch.equal(a, m.running_mean) for a, m in
               zip(before, [m for m in off.net.modules() if isinstance(m, torch.nn.BatchNorm3d)]))


def test_a_run_stopped_before_its_first_checkpoint_can_be_started_again(tmp_path):
    """Ctrl-C while the sweeps are preprocessed leaves config.json and tb/ without a last.pt: --resume
    says to start again, and a start without it takes the folder over (config.json is DC2's own)."""
    data, toml = cli_dataset(tmp_path)
    out = tmp_path / "run"
    (out / "tb").mkdir(parents=True)
    (out / "config.json").write_text('{"config": {}, "data": "elsewhere"}')
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    base = [sys.executable, "-m", "dc2core", "train", "--data", str(data), "--out", str(out), "--progress-format",
            "none", "--threads", "1"]
    r = subprocess.run(base + ["--resume"], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "stopped before its first checkpoint: start it again without --resume" in r.stderr
    r = subprocess.run(base + ["--config", str(toml), "--epochs", "1"], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert (out / "last.pt").is_file() and '"elsewhere"' not in (out / "config.json").read_text()
    (out / "notes.txt").write_text("mine")  # a folder with anything else is not taken over
    r = subprocess.run(base + ["--config", str(toml), "--epochs", "1"], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "not empty" in r.stderr


def test_train_names_a_mistaken_data_or_out(tmp_path):
    data, _ = cli_dataset(tmp_path)
    (tmp_path / "afile").write_text("x")
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    for extra, words in (([" --data", str(data / "manifest.csv"), "--out", str(tmp_path / "r")],
                          f"not a file: give {data}"),
                         (["--data", str(data), "--out", str(tmp_path / "afile")], "--out is a file, not a run folder")):
        extra = [e.strip() for e in extra]
        r = subprocess.run([sys.executable, "-m", "dc2core", "train", *extra, "--progress-format", "none"], env=env,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and words in r.stderr.strip().splitlines()[-1], r.stderr
    assert not (tmp_path / "r").exists() and (tmp_path / "afile").read_text() == "x"
