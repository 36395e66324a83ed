"""The 3D prostate segmentation of a reconstruction, on the volume's own grid.

One function for every front end (`dc2 reconstruct`, `dc2 compound`, batch, Slicer):

- masks given with the sweep (or found beside it): posed with the trajectory and compounded;
- otherwise the bundled (or given) 2D network predicts per-frame probabilities, which are
  posed, compounded, thresholded at 0.5, the largest connected component kept, holes filled.

The network needs no trajectory, so :func:`start_segmentation` can run it in a background
thread while the volume is compounded (torch and the numba kernels release the GIL), and
:meth:`PendingSegmentation.on_grid` poses the result once the grid is known.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import DC2Error, SweepError
from ..options import SEGMENTATION_MODES


class VolumeSegmentation(NamedTuple):
    """labelmap: (nz, ny, nx) uint8 on the grid (1 = prostate) or None; source: 'given' |
    'predicted' | None; per_frame: the (T, H, W) masks that were posed, or the predicted
    probabilities as a :class:`~.predict.FrameProbabilities` (network resolution; ``np.asarray``
    gives the (T, H, W) array)."""

    labelmap: np.ndarray | None
    source: str | None
    per_frame: np.ndarray | None
    seconds: float
    note: str | None = None
    model: dict | None = None  # the predicting network (model_summary), for report.json


def segment_on_grid(sweep, poses, grid, *, mode: str = "auto", model=None, device="cpu", progress=None,
                    max_memory_gb: float | None = None, mirror: bool | None = None,
                    zoom: bool | None = None) -> VolumeSegmentation:
    """Segment the prostate of ``sweep`` posed by ``poses`` (T, 4, 4) on ``grid``.

    Args:
        mode: 'auto' (given masks, else predicted), 'given', 'predict' or 'none'.
        model: segmentation checkpoint path (None = the bundled model).
        mirror: average the network's probabilities with those of the mirrored frames (None:
            :data:`~.predict.DEFAULT_MIRROR`).
        zoom: the second, zoomed pass on frames coarser than the model's training frames (None:
            :data:`~.predict.DEFAULT_ZOOM`).
    """
    pending = start_segmentation(sweep, mode=mode, model=model, device=device, background=False, progress=progress,
                                 mirror=mirror, zoom=zoom)
    return pending.on_grid(poses, grid, max_memory_gb=max_memory_gb, progress=progress)


def model_summary(model) -> dict:
    """What report.json says of the segmentation network: its file, whether it is the bundled one,
    what it was fine-tuned from (``dc2 train-segmentation --init``), if anything, and how many
    networks it averages (``dc2 ensemble-segmentation``; 1: a single one)."""
    from .model import BUNDLED

    src = getattr(model, "source", None)
    prov = getattr(model, "provenance", None) or {}
    init = prov.get("init")
    return {"path": src, "bundled": bool(src) and Path(src).resolve() == BUNDLED.resolve(),
            "fine_tuned_from": ({k: init.get(k) for k in ("path", "sha256")} if isinstance(init, dict) else None),
            "backend": getattr(model, "backend", "torch"),
            "members": int(getattr(getattr(model, "config", None), "members", 1))}


def spare_core() -> bool:
    """Whether a core is free for the network beside the compounding: more than one CPU and a
    1-minute load average below (CPUs - 1). On a busy machine (or a VM that runs as about one
    core, see MACHINE-NOTES) a second thread only adds switching and GIL waits, so the network
    then runs first, alone. Either way the labelmap is the same (up to the float rounding of
    one or two torch threads); only the timing differs."""
    import os

    cpus = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except OSError:  # not available on this platform
        return cpus > 1
    return cpus > 1 and load < cpus - 1


def start_segmentation(sweep, *, mode: str = "auto", model=None, device="cpu", background: bool = True,
                       progress=None, mirror: bool | None = None, zoom: bool | None = None) -> "PendingSegmentation":
    """Decide where the segmentation comes from and, for a predicted one, load the network and
    start it on every frame (in a daemon thread when ``background``, on one torch thread so that
    the compounding has the other core; its progress is not reported, as the volume's is
    meanwhile; ``mirror`` and ``zoom`` as for :func:`segment_on_grid`). Errors of the choice (bad mode, masks asked for
    but absent, an unreadable model) are raised here; errors of the network on
    :meth:`PendingSegmentation.on_grid`."""
    if mode not in SEGMENTATION_MODES:
        raise DC2Error(f"segmentation mode must be one of {SEGMENTATION_MODES}, got {mode!r}")
    if mode == "none":
        return PendingSegmentation(sweep, None)
    if sweep.masks is not None and mode in ("auto", "given"):
        return PendingSegmentation(sweep, "given")
    if mode == "given":
        raise SweepError("given masks were asked for, but the sweep has none", path=sweep.meta.get("source"))
    from .model import load_segmentation_model

    t0 = time.perf_counter()
    try:
        net = load_segmentation_model(model, device=device, backend="auto", threads=1 if background else None)
    except DC2Error as e:
        if mode == "auto" and model is None:
            return PendingSegmentation(sweep, None, note=f"no segmentation: {e}")
        raise
    from .predict import DEFAULT_MIRROR

    mirror = DEFAULT_MIRROR if mirror is None else bool(mirror)
    pending = PendingSegmentation(sweep, "predicted", seconds=time.perf_counter() - t0)
    pending.model = {**model_summary(net), "mirror_average": mirror}
    pending.start(net, background=background, progress=progress, mirror=mirror, zoom=zoom)
    return pending


class PendingSegmentation:
    """A segmentation being prepared (see :func:`start_segmentation`)."""

    def __init__(self, sweep, source: str | None, *, note: str | None = None, seconds: float = 0.0):
        self.sweep, self.source, self.note = sweep, source, note
        self.model = None
        self.network_seconds = seconds  # model load + network (+ the wait for it, when in the foreground)
        self._probs = self._error = None
        self._thread: threading.Thread | None = None

    @property
    def background(self) -> bool:
        """Whether the network runs (ran) in a background thread."""
        return self._thread is not None

    def start(self, net, *, background: bool, progress=None, mirror: bool | None = None,
              zoom: bool | None = None) -> None:
        from .predict import DEFAULT_MIRROR, DEFAULT_ZOOM, predict_frame_probabilities

        mirror = DEFAULT_MIRROR if mirror is None else bool(mirror)
        zoom = DEFAULT_ZOOM if zoom is None else bool(zoom)

        def work():
            t0 = time.perf_counter()
            torch = threads = None
            if background and net.net is not None:  # one core for the network, the other for the compounding
                from ..runtime import setup_torch

                torch = setup_torch()
                threads = torch.get_num_threads()
                torch.set_num_threads(1)
            try:
                self._probs = predict_frame_probabilities(net, self.sweep, progress=None if background else progress,
                                                          threads=1 if background else None, mirror=mirror,
                                                          zoom=zoom)
            except BaseException as e:  # re-raised in on_grid, in the caller's thread
                self._error = e
            finally:
                if torch is not None:
                    torch.set_num_threads(threads)
            self.network_seconds += time.perf_counter() - t0

        if background:
            self._thread = threading.Thread(target=work, name="dc2-segmentation", daemon=True)
            self._thread.start()
        else:
            if progress is not None:
                progress.stage("segment", self.sweep.n_frames)
            work()

    def on_grid(self, poses, grid, *, max_memory_gb: float | None = None, progress=None) -> VolumeSegmentation:
        """The labelmap on ``grid`` (waiting for the network if it still runs). ``seconds`` of the
        result: the time spent here (waiting and compounding), plus the whole network time when
        it ran in the foreground."""
        from ..compounding import compound_masks

        t0 = time.perf_counter()
        sweep = self.sweep
        kw = {"image_affine": sweep.image_affine}  # a non-rigid calibration places masks as it places pixels
        if max_memory_gb is not None:
            kw["max_memory_gb"] = max_memory_gb
        if self.source is None:
            return VolumeSegmentation(None, None, None, 0.0, note=self.note)
        if self.source == "given":
            lab = compound_masks(sweep.masks, poses, grid, sweep.spacing, field=sweep.field, **kw)
            return VolumeSegmentation(lab, "given", sweep.masks, time.perf_counter() - t0)
        background = self.background
        if background:
            if progress is not None:
                progress.stage("segment")
            self._thread.join()
        if self._error is not None:
            raise self._error
        probs = self._probs  # at the network's resolution
        if self.model is not None:  # report.json: whether (and where) the network zoomed to the gland
            self.model = {**self.model, "zoom": probs.zoom}
        lab = compound_masks(probs.small, poses, grid, sweep.spacing, field=sweep.field, largest_component=True,
                             frame_shape=probs.frame_shape, **kw)
        spent = time.perf_counter() - t0 + (0.0 if background else self.network_seconds)
        return VolumeSegmentation(lab, "predicted", probs, spent, model=self.model)
