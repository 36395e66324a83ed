"""Segment labels (eq. 1, reversal), label scale, manifest, case-wise batching."""
import numpy as np
import pytest
from helpers import sweeps, tiny_config

from dc2core.errors import DC2Error
from dc2core.geometry import poses_to_params, segment_mean
from dc2core.training.data import (CaseBatcher, compute_label_scale, load_cases, make_batch, prepare_case,
                                   read_manifest, segment_labels)


def test_labels_forward_and_reversed_from_the_poses():
    poses = sweeps(1, t=12)[0].poses
    n = 5
    fwd, rev = segment_labels(poses, n)
    np.testing.assert_allclose(fwd, segment_mean(poses_to_params(poses), n))
    for k in (0, 3, 7):  # reversed play = the same frames with the poses in reverse order
        np.testing.assert_allclose(rev[k], poses_to_params(poses[k:k + n][::-1]).mean(0), atol=1e-9)


def test_label_scale_is_rms_and_guards_static_dofs():
    cfg = tiny_config()
    cs = [prepare_case(s, cfg, case=f"c{k}") for k, s in enumerate(sweeps(2))]
    lab = np.concatenate([c.labels for c in cs])
    np.testing.assert_allclose(compute_label_scale(cs), np.sqrt((lab ** 2).mean(0)))
    cs[0].labels[:] = 0
    cs[1].labels[:, 2] = 0
    cs[1].labels[:, :2] = 1
    sc = compute_label_scale(cs)
    assert sc[2] == 1.0 and np.all(sc > 0)


@pytest.mark.parametrize("world", [1, 2, 3])
def test_casewise_batches_cover_every_segment_once(world):
    n_seg = [11, 7, 15, 4, 9]
    per_rank = [CaseBatcher(n_seg, batch_size=8, cases_per_batch=2, seed=3, rank=r, world=world).batches(0)
                for r in range(world)]
    assert len({len(b) for b in per_rank}) == 1
    allb = [b for bs in per_rank for b in bs]
    for b in allb:
        assert len(np.unique(b[:, 0])) <= 2 and len(b) <= 8
    items = {tuple(x) for b in allb for x in b}
    assert len(items) == sum(len(b) for b in allb)  # no repeats
    if world == 1:
        assert items == {(c, s) for c, n in enumerate(n_seg) for s in range(n)}


def test_batch_order_depends_on_seed_and_epoch_only():
    b = lambda seed, ep: CaseBatcher([10, 10, 10], batch_size=6, cases_per_batch=3, seed=seed).batches(ep)  # noqa: E731
    assert all((x == y).all() for x, y in zip(b(1, 0), b(1, 0)))
    assert any(not np.array_equal(x, y) for x, y in zip(b(1, 0), b(1, 1)))


def test_make_batch_shapes_and_reversal():
    cfg = tiny_config()
    cs = [prepare_case(s, cfg, case=f"c{k}") for k, s in enumerate(sweeps(2))]
    scale = compute_label_scale(cs)
    items = np.array([[0, 0], [0, 3], [1, 2]])
    x, y, case = make_batch(cs, items, scale, 4, np.random.default_rng(0), reverse_p=1.0)
    assert x.shape == (3, 1, 4, 32, 32) and y.shape == (3, 6) and case.tolist() == [0, 0, 1]
    np.testing.assert_array_equal(x[1, 0], cs[0].frames[3:7][::-1])
    np.testing.assert_allclose(y[2], cs[1].rev_labels[2] / scale, rtol=1e-6)
    x2, y2, _ = make_batch(cs, items, scale, 4, np.random.default_rng(0), intensity_aug=True)
    assert not np.allclose(x2[0, 0], cs[0].frames[0:4])
    np.testing.assert_allclose(y2[0], cs[0].labels[0] / scale, rtol=1e-6)


def write_dataset(tmp_path, sws, splits):
    lines = ["case,patient,split,path"]
    for k, (s, sp) in enumerate(zip(sws, splits)):
        np.savez(tmp_path / f"s{k}.npz", frames=s.frames, poses=s.poses, spacing=s.spacing)
        lines.append(f"s{k},p{k},{sp},s{k}.npz")
    (tmp_path / "manifest.csv").write_text("\n".join(lines) + "\n")


def npz_reader(path):
    from dc2core.sweep import Sweep

    d = np.load(path)
    return Sweep(frames=d["frames"], spacing=tuple(d["spacing"]), poses=d["poses"], meta={"source": path})


def test_manifest_and_load_cases(tmp_path):
    write_dataset(tmp_path, sweeps(3), ["train", "val", "test"])
    rows = read_manifest(tmp_path)
    assert [r["split"] for r in rows] == ["train", "val", "test"] and rows[0]["path"].endswith("s0.npz")
    cfg = tiny_config()
    cs = load_cases(tmp_path, cfg, reader=npz_reader, cache_dir=tmp_path / "cache")
    assert [c.split for c in cs] == ["train", "val"] and cs[0].frames.shape == (14, 32, 32)
    again = load_cases(tmp_path, cfg, reader=npz_reader, cache_dir=tmp_path / "cache")  # from the .npy cache
    np.testing.assert_array_equal(again[0].frames, cs[0].frames)


@pytest.mark.parametrize("text,match", [
    ("case,split,path\na,train,x\n", "lacks columns"),
    ("case,patient,split,path\na,p,training,x\n", "split"),
    ("case,patient,split,path\na,p,train,x\nb,p,val,y\n", "appears in both"),
    ("case,patient,split,path\n", "no sweeps"),
])
def test_bad_manifests(tmp_path, text, match):
    (tmp_path / "manifest.csv").write_text(text)
    with pytest.raises(DC2Error, match=match):
        read_manifest(tmp_path)


def test_missing_manifest(tmp_path):
    with pytest.raises(DC2Error, match="manifest.csv"):
        read_manifest(tmp_path)


def test_untracked_sweep_is_refused():
    cfg = tiny_config()
    with pytest.raises(DC2Error, match="tracked"):
        prepare_case(sweeps(1)[0].with_(poses=None), cfg, case="x")


def _mirror_case(motion_params, t=10, n=4):
    """A case whose every gap is ``params_to_matrix(motion_params)``; preprocessing of a real sweep."""
    from dc2core.geometry import params_to_matrix

    cfg = tiny_config()
    sw = sweeps(1, t=t)[0]
    m = params_to_matrix(motion_params)
    poses = [np.eye(4)]
    for _ in range(t - 1):
        poses.append(poses[-1] @ m)
    import dataclasses

    return prepare_case(dataclasses.replace(sw, poses=np.array(poses)), cfg, case="c0")


def test_mirrored_labels_flip_the_lateral_dofs_and_keep_the_others():
    from dc2core.training.data import mirror_matrix

    # a tilt about the image x axis and a push in depth and elevation: unchanged by the reflection
    c = _mirror_case([0.0, 0.3, -0.2, 0.5, 0.0, 0.0])
    np.testing.assert_allclose(c.mir_labels, c.labels, atol=1e-9)
    # a lateral slide: its sign flips
    c = _mirror_case([0.4, 0.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(c.mir_labels[:, 0], -c.labels[:, 0], atol=1e-9)
    np.testing.assert_allclose(c.mir_labels[:, 1:], 0, atol=1e-9)
    # rotations about y and z flip sign; the mirrored motion moves points as their mirror images
    c = _mirror_case([0.1, 0.2, 0.3, 0.4, 0.6, -0.8])
    np.testing.assert_allclose(c.mir_labels[:, 4:], -c.labels[:, 4:], atol=1e-9)
    np.testing.assert_allclose(c.mir_labels[:, 3], c.labels[:, 3], atol=1e-9)
    x = mirror_matrix(c.geometry)
    assert np.allclose(x @ x, np.eye(4))
    # the reflection sends the centre of network column k to that of column S-1-k, any row
    to_mm = c.geometry.network_pixel_to_image_mm
    s = c.geometry.size
    for k, row in ((0, 0), (3, 7), (s - 1, s // 2)):
        p = to_mm @ [k, row, 1]
        q = to_mm @ [s - 1 - k, row, 1]
        np.testing.assert_allclose(x @ [p[0], p[1], 0, 1], [q[0], q[1], 0, 1], atol=1e-9)
    # with a rotation present tX is not just negated: the lever arm of the centre column
    from dc2core.geometry import params_to_matrix

    m = params_to_matrix([0.1, 0.2, 0.3, 0.4, 0.6, -0.8])
    xc = x[0, 3] / 2
    want = m[0, 3] * -1 + 2 * xc - 2 * xc * m[0, 0]    # (X M X)[0, 3] = -(m03 + 2 xc m00) + 2 xc
    assert abs(want - c.mir_labels[0, 0]) < 1e-9 and abs(c.mir_labels[0, 0] + c.labels[0, 0]) > 1e-4


def test_make_batch_mirrors_the_frames_with_their_labels():
    cfg = tiny_config()
    cs = [prepare_case(s, cfg, case=f"c{k}") for k, s in enumerate(sweeps(2))]
    scale = compute_label_scale(cs)
    items = np.array([[0, 1], [1, 2]])
    x, y, _ = make_batch(cs, items, scale, 4, np.random.default_rng(0), mirror_p=1.0)
    np.testing.assert_array_equal(x[0, 0], cs[0].frames[1:5][:, :, ::-1])
    np.testing.assert_allclose(y[1], cs[1].mir_labels[2] / scale, rtol=1e-6)
    x, y, _ = make_batch(cs, items, scale, 4, np.random.default_rng(0), mirror_p=1.0, reverse_p=1.0)
    np.testing.assert_array_equal(x[1, 0], cs[1].frames[2:6][::-1][:, :, ::-1])
    np.testing.assert_allclose(y[1], cs[1].mir_rev_labels[2] / scale, rtol=1e-6)
    # without mirroring the batch draws exactly what it drew before mirroring existed:
    # the reversal coin flips, then the intensity gain and offset
    rng = np.random.default_rng(5)
    rng.random(2)
    gain = rng.uniform(0.8, 1.25, (2, 1, 1, 1, 1)).astype(np.float32)
    offset = rng.uniform(-0.2, 0.2, (2, 1, 1, 1, 1)).astype(np.float32)
    x0 = make_batch(cs, items, scale, 4, np.random.default_rng(5), intensity_aug=True, mirror_p=0.0)[0]
    np.testing.assert_array_equal(x0[0, 0], cs[0].frames[1:5] * gain[0, 0] + offset[0, 0])
    x1 = make_batch(cs, items, scale, 4, np.random.default_rng(5), intensity_aug=True, mirror_p=1e-9)[0]
    assert not np.array_equal(x0, x1)   # asking for mirroring draws its coins first


def test_motion_training_reads_a_tusrec_scan_through_its_rows_calibration(tmp_path):
    """`dc2 train`'s loader passes a row's calibration_path to the reader (a TUS-REC scan needs one:
    it was refused before, with a pointer to a flag `dc2 train` does not have)."""
    import h5py

    rng = np.random.default_rng(0)
    with h5py.File(tmp_path / "scan01.h5", "w") as f:
        f["frames"] = rng.integers(0, 255, size=(12, 40, 48), dtype=np.uint8)
        tf = np.repeat(np.eye(4)[None], 12, axis=0)
        tf[:, 2, 3] = 0.3 * np.arange(12)
        f["tforms"] = tf
    rows = ["0.3,0,0,0", "0,0.3,0,0", "0,0,1,0", "0,0,0,1"] * 2
    (tmp_path / "calib_matrix.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "manifest.csv").write_text("case,patient,split,path,calibration_path\n"
                                           "t,P1,train,scan01.h5,calib_matrix.csv\n")
    cases = load_cases(tmp_path, tiny_config(), splits=("train",))
    assert [c.case for c in cases] == ["t"] and len(cases[0].poses) == 12
