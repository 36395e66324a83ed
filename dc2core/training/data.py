"""Training data: manifest, preprocessed cases, segment labels, case-wise batches.

A dataset folder holds ``manifest.csv`` with at least the columns ``case, patient, split,
path`` (path relative to the folder; split in train / val / test). Each sweep is read once
with :func:`dc2core.io.read_sweep`, preprocessed once (``apply_preprocess``) and kept in
memory (or memory-mapped from an ``.npy`` cache).

Segments: every start k of every training sweep gives frames k .. k+N-1 and the label
``segment_mean(poses_to_params(poses), N)[k]`` (paper eq. 1, mm / deg). Reversed play
(augmentation) of the same frames has gaps ``inv(M_j)`` in reverse order; its label is the
mean of ``matrix_to_params(inv(M_j))`` over the same gaps, computed exactly from the poses.
Mirrored play (augmentation, not in the paper) flips the network input left-right; it is
the same sweep seen through the reflection ``X`` of the image frame about the input's
centre column, so its gaps are ``X M_j X`` (proper rigid motions again), and its labels
are computed exactly from them too.
Network targets are ``label / label_scale`` with ``label_scale`` the per-DOF RMS of the
training labels (stored in the checkpoint).

Frames a reader left out (an INVALID image or tracking status, :mod:`dc2core.io.dropout`): a
sweep is cut there into runs of consecutive file frames (:func:`split_at_dropouts`), each run a
case of its own, so no segment and no gap label spans a frame that is not there; runs too short
for one segment are skipped, and the counts go to the log and to the model's ``training_data``
(``dropouts``). ``dc2 train-speckle`` and ``dc2 calibrate`` cut their sweeps the same way.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DC2Error, SweepError
from ..geometry import invert_rigid, matrix_to_params, relative_motion, segment_mean
from ..io.manifest import read_manifest  # noqa: F401  (re-exported: the one manifest reader)
from ..preprocess import apply_preprocess, fit_preprocess



@dataclass
class CaseData:
    """One preprocessed tracked sweep.

    Attributes:
        case, patient, split: from the manifest.
        frames: (T, S, S) float32 preprocessed frames.
        poses: (T, 4, 4) frame_to_world, mm.
        labels: (T-N+1, 6) forward segment labels, mm / deg.
        rev_labels: (T-N+1, 6) labels of the same segments played backwards.
        geometry: the :class:`PreprocessGeometry` of this sweep.
        mir_labels, mir_rev_labels: the same for the input mirrored left-right
            (:func:`mirror_matrix`), forwards and backwards.
    """

    case: str
    patient: str
    split: str
    frames: np.ndarray
    poses: np.ndarray
    labels: np.ndarray
    rev_labels: np.ndarray
    geometry: object
    mir_labels: np.ndarray | None = None
    mir_rev_labels: np.ndarray | None = None
    dropout: dict | None = None  # the source sweep's :func:`split_at_dropouts` info, when it was cut

    @property
    def n_segments(self) -> int:
        return int(self.labels.shape[0])


def segment_labels(poses: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(T, 4, 4) poses -> (forward, reversed) (T-N+1, 6) segment labels [mm, deg]."""
    motions = relative_motion(poses)
    fwd = segment_mean(matrix_to_params(motions), n)
    rev = segment_mean(matrix_to_params(invert_rigid(motions)), n)
    return fwd, rev


def mirror_matrix(geometry) -> np.ndarray:
    """(4, 4) reflection ``x -> 2 x_c - x`` of the image frame about the network input's centre column.

    Flipping the preprocessed input left-right (network column ``c -> S-1-c``) shows the
    frames as seen through this reflection: ``x_c = sx * (x0 + (bw - 1) / 2)`` for the
    source box ``(x0, y0, bw, bh)``.
    """
    x0, _, bw, _ = geometry.box
    m = np.eye(4)
    m[0, 0] = -1.0
    m[0, 3] = 2.0 * geometry.spacing[0] * (x0 + (bw - 1) / 2)
    return m


def mirrored_segment_labels(poses: np.ndarray, n: int, mirror: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(forward, reversed) segment labels of the sweep mirrored by ``mirror`` (its own inverse)."""
    motions = mirror @ relative_motion(poses) @ mirror
    fwd = segment_mean(matrix_to_params(motions), n)
    rev = segment_mean(matrix_to_params(invert_rigid(motions)), n)
    return fwd, rev


def prepare_case(sweep, cfg, *, case: str, patient: str = "", split: str = "train", cache_dir=None) -> CaseData:
    """Preprocess one tracked :class:`Sweep` for training with ``cfg`` (a :class:`Config`)."""
    poses = sweep.require_poses(why="training")
    n = cfg.model.n_frames
    sweep.require_frames(n + 1, why=f"training with N={n}")
    geom = fit_preprocess(sweep, cfg.preprocess)
    frames = None
    if cache_dir is not None:
        p = Path(cache_dir) / f"{case}_S{cfg.preprocess.size}_{cfg.preprocess.mode}.npy"
        if p.is_file():
            frames = np.load(p, mmap_mode="r")
            if frames.shape != (sweep.n_frames, cfg.preprocess.size, cfg.preprocess.size):
                frames = None
    if frames is None:
        frames = apply_preprocess(sweep.frames, geom, cfg.preprocess)
        if cache_dir is not None:
            Path(cache_dir).mkdir(parents=True, exist_ok=True)
            np.save(p, frames)
    fwd, rev = segment_labels(poses, n)
    mfwd, mrev = mirrored_segment_labels(poses, n, mirror_matrix(geom))
    return CaseData(case=str(case), patient=str(patient), split=str(split), frames=frames, poses=poses,
                    labels=fwd, rev_labels=rev, geometry=geom, mir_labels=mfwd, mir_rev_labels=mrev)


def split_at_dropouts(sweep, min_frames: int, *, name: str | None = None):
    """``sweep`` cut where its reader left file frames out (:func:`dc2core.io.dropout.consecutive_runs`).

    Returns:
        (runs, info): the runs of at least ``min_frames`` consecutive file frames, each a
        :meth:`~dc2core.sweep.Sweep.subset` named ``<name>_f<first>-<last>`` (file frame numbers);
        ``info`` None when nothing was left out (then ``runs`` is ``[sweep]`` itself, whatever its
        length), else a dict: ``case``, ``frames_in_file``, ``frames_left_out``, ``runs`` and
        ``runs_skipped`` ([first, last] file frames), ``frames_in_skipped_runs``, ``min_frames``.
    """
    from ..io.dropout import consecutive_runs, file_frames

    name = name or sweep.name
    parts = consecutive_runs(sweep)
    if len(parts) == 1:
        return [sweep], None
    f = file_frames(sweep)
    runs, used, skipped = [], [], []
    for idx in parts:
        span = [int(f[idx[0]]), int(f[idx[-1]])]
        if idx.size < min_frames:
            skipped.append(span)
            continue
        used.append(span)
        runs.append(sweep.subset(idx).with_(name=f"{name}_f{span[0]}-{span[1]}",
                                            meta={**sweep.meta, "kept_frames": [int(k) for k in f[idx]],
                                                  "run_of_file_frames": span}))
    n_file = int(sweep.meta.get("n_frames_in_file", f[-1] + 1))
    info = {"case": str(name), "frames_in_file": n_file, "frames_left_out": int(n_file - sweep.n_frames),
            "runs": used, "runs_skipped": skipped,
            "frames_in_skipped_runs": int(sum(b - a + 1 for a, b in skipped)), "min_frames": int(min_frames)}
    return runs, info


def dropout_message(info: dict) -> str:
    """One line for the log about a sweep :func:`split_at_dropouts` cut."""
    spans = lambda v: ", ".join(f"{a}-{b}" for a, b in v) or "none"  # noqa: E731
    return (f"{info['case']}: {info['frames_left_out']} of {info['frames_in_file']} frames left out by the reader "
            f"(INVALID status): cut into runs of consecutive frames, so no segment or gap spans them; runs used "
            f"(file frames): {spans(info['runs'])}; skipped, shorter than {info['min_frames']} frames: "
            f"{spans(info['runs_skipped'])}")


def dropout_summary(infos) -> dict | None:
    """The totals of :func:`split_at_dropouts` infos (one per cut sweep) for a model's provenance."""
    infos = [i for i in infos if i]
    if not infos:
        return None
    return {"sweeps_cut": len(infos), "frames_left_out": sum(i["frames_left_out"] for i in infos),
            "runs_used": sum(len(i["runs"]) for i in infos), "runs_skipped": sum(len(i["runs_skipped"]) for i in infos),
            "frames_in_skipped_runs": sum(i["frames_in_skipped_runs"] for i in infos),
            "min_run_frames": max(i["min_frames"] for i in infos), "per_sweep": infos}


def split_sweeps_at_dropouts(sweeps, min_frames: int, *, progress=None):
    """:func:`split_at_dropouts` of each sweep: (runs, index of each run's sweep, :func:`dropout_summary`);
    each cut sweep is said once to ``progress`` (its ``message``)."""
    runs, group, infos = [], [], []
    for k, s in enumerate(sweeps):
        r, info = split_at_dropouts(s, min_frames)
        runs += r
        group += [k] * len(r)
        if info is not None:
            infos.append(info)
            if progress is not None:
                progress.message(dropout_message(info))
    return runs, group, dropout_summary(infos)


def load_cases(data_dir, cfg, *, splits=("train", "val"), reader=None, cache_dir=None, progress=None) -> list[CaseData]:
    """Read and preprocess the sweeps of ``splits`` listed in the manifest.

    A sweep whose reader left frames out is cut into runs of consecutive frames
    (:func:`split_at_dropouts`): each run of at least N+1 frames is a case ``<case>_f<first>-<last>``.

    Args:
        reader: ``path -> Sweep`` (default: the row's sweep read with its manifest columns,
            :func:`dc2core.io.manifest.read_row_sweep`).
    """
    from ..io.manifest import read_row_sweep

    rows = [r for r in read_manifest(data_dir) if r["split"] in splits]
    out = []
    if progress is not None:
        progress.stage("preprocess", total=len(rows))
    for k, row in enumerate(rows):
        try:
            # masks are not used for motion training
            sweep = reader(row["path"]) if reader is not None else read_row_sweep(row, masks=None)
            n = cfg.model.n_frames
            runs, info = split_at_dropouts(sweep, n + 1, name=row["case"])
            if info is not None:
                msg = dropout_message(info)
                if progress is not None:
                    progress.message(msg)
                if not runs:
                    raise SweepError(f"no run of N+1={n + 1} consecutive frames to train on ({msg})")
            for run in runs:
                out.append(prepare_case(run, cfg, case=row["case"] if info is None else run.name,
                                        patient=row["patient"], split=row["split"], cache_dir=cache_dir))
                out[-1].dropout = info
        except SweepError as e:
            raise DC2Error(f"case {row['case']}: {e}", path=row["path"]) from e
        if progress is not None:
            progress.update(k + 1, len(rows))
    return out


def mean_label(cases) -> np.ndarray:
    """(6,) mean segment label of the training cases [mm, deg] (the linear-motion prior)."""
    return np.concatenate([c.labels for c in cases]).mean(0)


def compute_label_scale(cases) -> np.ndarray:
    """(6,) per-DOF RMS of the training labels (1 where a DOF never moves)."""
    lab = np.concatenate([c.labels for c in cases])
    rms = np.sqrt((lab ** 2).mean(0))
    return np.where(rms > 1e-6, rms, 1.0)


def training_data_summary(cases) -> dict:
    """[min, max] of the geometry the model was trained on (see ``PreprocessGeometry.describe``)."""
    ds = [c.geometry.describe() for c in cases]
    out = {}
    for key in ds[0]:
        vals = np.array([np.ravel(d[key]) for d in ds])
        out[key] = [float(vals.min()), float(vals.max())]
    out["n_cases"] = len(cases)
    out["n_segments"] = int(sum(c.n_segments for c in cases))
    infos = {c.dropout["case"]: c.dropout for c in cases if c.dropout}
    if infos:  # sweeps cut at frames their reader left out (split_at_dropouts)
        out["dropouts"] = dropout_summary(list(infos.values()))
    return out


class CaseBatcher:
    """Case-wise batches: each batch holds ``batch_size // cases_per_batch`` segments of each of
    ``cases_per_batch`` cases, and every segment is visited once per epoch.

    The order depends only on (seed, epoch). Under DDP each of ``world`` ranks takes every
    ``world``-th batch (after trimming so all ranks take the same number of steps).
    """

    def __init__(self, n_segments: list[int], *, batch_size: int, cases_per_batch: int, seed: int,
                 rank: int = 0, world: int = 1):
        if not n_segments or min(n_segments) < 1:
            raise ValueError(f"every case needs at least one segment, got {n_segments}")
        self.n_segments = list(n_segments)
        self.per_case = max(1, batch_size // cases_per_batch)
        self.cases_per_batch = cases_per_batch
        self.seed, self.rank, self.world = seed, rank, world

    def batches(self, epoch: int) -> list[np.ndarray]:
        """List of (B, 2) int arrays of (case index, segment start)."""
        rng = np.random.default_rng([self.seed, epoch, 7])
        groups = []
        for c, n in enumerate(self.n_segments):
            order = rng.permutation(n)
            for g in range(0, n, self.per_case):
                groups.append(np.stack([np.full(len(order[g:g + self.per_case]), c), order[g:g + self.per_case]], 1))
        groups = [groups[i] for i in rng.permutation(len(groups))]
        out = [np.concatenate(groups[i:i + self.cases_per_batch]) for i in range(0, len(groups), self.cases_per_batch)]
        keep = len(out) // self.world * self.world if len(out) >= self.world else len(out)
        return out[self.rank:keep:self.world] if self.world > 1 else out

    def __len__(self) -> int:
        return len(self.batches(0))


def make_batch(cases, items: np.ndarray, label_scale: np.ndarray, n: int, rng, *, reverse_p: float = 0.0,
               intensity_aug: bool = False, mirror_p: float = 0.0):
    """Gather one batch (``mirror_p``: probability of a left-right mirrored segment).

    Returns:
        x: (B, 1, N, S, S) float32; y: (B, 6) float32 normalised labels; case: (B,) int64.
    """
    b = len(items)
    s = cases[int(items[0, 0])].frames.shape[-1]
    x = np.empty((b, 1, n, s, s), np.float32)
    y = np.empty((b, 6), np.float64)
    rev = rng.random(b) < reverse_p
    # drawn only when asked, so runs without mirroring keep their random stream
    mir = rng.random(b) < mirror_p if mirror_p > 0 else np.zeros(b, bool)
    for k, (c, st) in enumerate(items):
        cd = cases[int(c)]
        seg = cd.frames[st:st + n]
        seg = seg[::-1] if rev[k] else seg
        if mir[k]:
            if cd.mir_labels is None:
                raise ValueError(f"case {cd.case} has no mirrored labels (prepare it with prepare_case)")
            x[k, 0] = seg[:, :, ::-1]
            y[k] = cd.mir_rev_labels[st] if rev[k] else cd.mir_labels[st]
        else:
            x[k, 0] = seg
            y[k] = cd.rev_labels[st] if rev[k] else cd.labels[st]
    if intensity_aug:
        gain = rng.uniform(0.8, 1.25, (b, 1, 1, 1, 1)).astype(np.float32)
        offset = rng.uniform(-0.2, 0.2, (b, 1, 1, 1, 1)).astype(np.float32)
        x = x * gain + offset
    return x, (y / label_scale).astype(np.float32), items[:, 0].astype(np.int64)
