"""Per-frame prostate probabilities for a sweep, and how steady they are along it.

``predict_frame_probabilities`` runs the network on every frame (with its neighbours as
channels), and by default again on the laterally mirrored frames, and averages the two
(:data:`DEFAULT_MIRROR`); it optionally smooths the probabilities along the sweep with a Gaussian
over time: a :class:`FrameProbabilities`, kept at the network's resolution. Frames that cover
more tissue than the network's training frames did (a deep abdominal sector: its gland spans
few network pixels) get a second, zoomed pass on a window around the gland the first pass found
(:data:`DEFAULT_ZOOM`, :func:`zoom_grid`). ``predict_probabilities``
resizes them back to the frame geometry and zeroes them outside the imaging field. The 3D
labelmap is made by ``dc2core.compounding.compound_masks``, which takes the network-resolution
probabilities directly (``frame_shape=``) and interpolates each frame pixel in its splat.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from .frames import normalise_frames, resize_back, resize_frames, stack_input, sweep_scale, texture_map
from .model import SegmentationModel

#: Default Gaussian sigma (frames) of the smoothing of probabilities along the sweep. Chosen on
#: the validation split of the bundled model's data (60-frame simulated sweeps, ~0.8 mm per
#: frame): Dice and jitter both improved from sigma 0 to 3; 2 is the conservative middle.
DEFAULT_TEMPORAL_SIGMA = 2.0

#: Average the network's probabilities with those of the laterally mirrored input (mirrored back):
#: the look a probe held the other way round gives, which the network was trained on (its lateral
#: flip augmentation). It costs a second pass of the network. Measured with the fifth bundled
#: model on the 110 sweeps of ``benchmarks.segmentation_families`` (eight looks, and three with
#: the wide-lens probe): 3D Dice 0.929 -> 0.933 and 0.880 -> 0.885, higher on 92 of the 110
#: (docs/segmentation.md, "Mirrored and averaged").
DEFAULT_MIRROR = True

#: Zoom to the gland when the frames are coarser than the network's training frames: the network
#: learnt the prostate at the scale of those frames (the whole frame resized to S x S), so a frame
#: that spans more tissue shows the gland in fewer network pixels than it ever saw. Such frames
#: (per axis: the frame's extent in mm against :func:`reference_extent_mm`) are resized to a grid
#: of (Gy, Gx) >= (S, S) network pixels of the reference size, and the network runs again on the
#: S x S window of it centred on the first pass's gland (the weighted median of its mass); the
#: probabilities are that window's, 0 outside it. Frames within the training scale are left as
#: they are (one pass). docs/segmentation.md, "Zoom to the gland", has the measurements.
DEFAULT_ZOOM = True

#: (height, width) mm of the bundled model's training frames, the median: 240 x 320 frames of the
#: simulator's probe ranges (``dc2core.simulate.probe.PROBE_RANGES``, a fan filling the frame: a
#: median pixel of 0.398 mm), the reference for models whose provenance does not record
#: ``frame_extent_mm`` (models trained before it did).
REFERENCE_FRAME_MM = (95.6, 127.4)

#: A zoom of less than this on both axes is not worth a second pass.
MIN_ZOOM = 1.05
#: The zoom is at most this per axis (measured up to 1.29, docs/segmentation.md): the window then
#: still shows half the frame each way, whatever an implausibly coarse spacing says. A sweep whose
#: spacing is a reader's placeholder (``meta["spacing_placeholder"]``) is not zoomed at all.
MAX_ZOOM = 2.0


def smooth_along_sweep(probs: np.ndarray, sigma: float) -> np.ndarray:
    """(T, H, W) -> (T, H, W): Gaussian filter over time (axis 0) of ``sigma`` frames, ends replicated.

    ``sigma <= 0`` returns the input unchanged.
    """
    if sigma is None or sigma <= 0 or probs.shape[0] < 2:
        return probs
    from scipy.ndimage import gaussian_filter1d

    return gaussian_filter1d(probs.astype(np.float32), float(sigma), axis=0, mode="nearest", truncate=3.0)


@dataclass(frozen=True)
class FrameProbabilities:
    """Per-frame probabilities at the network's resolution, standing for full-frame ones.

    Attributes:
        small: (T, h, w) float32 in [0, 1], the network's output (smoothed along the sweep):
            (S, S), or, zoomed, (Gy, Gx) with the network's S x S window in it and 0 elsewhere.
        frame_shape: (H, W) of the frames they stand for.
        field: (H, W) bool imaging field, or None.
        zoom: None (one pass on the whole frame), or what the zoomed pass did: ``factor``
            (zy, zx), ``grid`` (Gy, Gx), ``window_px`` [row0, row1, col0, col1] in frame pixels
            and ``agreement``, :func:`pass_agreement` of the two passes.

    ``np.asarray(p)`` gives the (T, H, W) float32 full-frame probabilities (bilinear resize,
    0 outside the field), what :func:`predict_probabilities` returns; ``shape`` and ``dtype``
    are theirs, so it stands in for that array (e.g. in :func:`dc2core.evaluation.mask_metrics`).
    """

    small: np.ndarray
    frame_shape: tuple[int, int]
    field: np.ndarray | None = None
    zoom: dict | None = None

    @property
    def shape(self) -> tuple[int, int, int]:
        return (int(self.small.shape[0]), *(int(n) for n in self.frame_shape))

    @property
    def dtype(self):
        return np.dtype(np.float32)

    @property
    def ndim(self) -> int:
        return 3

    def __len__(self) -> int:
        return int(self.small.shape[0])

    def __array__(self, dtype=None, copy=None):
        probs = resize_back(self.small, self.frame_shape)
        if self.field is not None:
            probs[:, ~self.field] = 0.0
        return probs if dtype is None else probs.astype(dtype, copy=False)


def network_input(frames: np.ndarray, cfg, field=None, *, chunk: int = 32, grid: tuple[int, int] | None = None,
                  window: tuple[int, int] = (0, 0)) -> np.ndarray:
    """(T, H, W) frames -> (T, S, S) float32: ``resize_frames(normalise_frames(frames))``, the
    network's input, in chunks (a long sweep is never copied whole as float32). With ``grid``
    (Gy, Gx): the frames resized to that grid, and the S x S window of it whose top-left is
    ``window`` (row, column): the zoomed pass of :data:`DEFAULT_ZOOM`.

    For uint8 frames the normalisation (a function of the pixel value alone) is a 256-entry
    table built by ``normalise_frames`` itself and applied with ``cv2.LUT``: the same float32
    values, about ten times faster than dividing and clipping every pixel.
    """
    import cv2

    t = frames.shape[0]
    S = cfg.size
    a, b = (int(v) for v in window)
    scale = sweep_scale(frames, cfg, field)
    lut = None
    if frames.dtype == np.uint8:
        lut = normalise_frames(np.arange(256, dtype=np.uint8).reshape(1, 1, 256), cfg, scale=scale).reshape(1, 256)
    x = np.empty((t, S, S), dtype=np.float32)
    for start in range(0, t, chunk):
        part = frames[start:start + chunk]
        if lut is not None:
            norm = np.empty(part.shape, np.float32)
            for i in range(len(part)):
                norm[i] = cv2.LUT(part[i], lut)
        else:
            norm = normalise_frames(part, cfg, scale=scale)
        if grid is None:
            x[start:start + len(part)] = resize_frames(norm, S)
        else:
            x[start:start + len(part)] = resize_frames(norm, tuple(grid))[:, a:a + S, b:b + S]
    return x


def reference_extent_mm(model: SegmentationModel) -> tuple[float, float]:
    """(height, width) mm of the frames ``model`` was trained on: its provenance's
    ``frame_extent_mm`` (recorded by ``dc2 train-segmentation``; an ensemble: its first member's),
    else :data:`REFERENCE_FRAME_MM`."""
    prov = getattr(model, "provenance", None) or {}
    ext = prov.get("frame_extent_mm")
    if ext is None and isinstance(prov.get("members"), list) and prov["members"]:
        first = prov["members"][0]
        ext = (first.get("provenance") or {}).get("frame_extent_mm") if isinstance(first, dict) else None
    try:
        h, w = (float(v) for v in ext)
        if h > 0 and w > 0 and np.isfinite(h) and np.isfinite(w):
            return h, w
    except (TypeError, ValueError):
        pass
    return REFERENCE_FRAME_MM


def zoom_grid(frame_shape, spacing, reference_mm, size: int) -> tuple[tuple[float, float], tuple[int, int]] | None:
    """The zoom of :data:`DEFAULT_ZOOM` for frames of ``frame_shape`` (H, W) and ``spacing`` (sx, sy)
    mm: ``((zy, zx), (Gy, Gx))``, the factor per axis (frame extent over ``reference_mm``
    (height, width), at least 1, at most :data:`MAX_ZOOM` and the frame's pixels over ``size``)
    and the grid the frame is resized to (``round(size * z)``); None when no axis reaches
    :data:`MIN_ZOOM`."""
    H, W = (int(n) for n in frame_shape)
    sx, sy = (float(v) for v in np.ravel(spacing)[:2])
    ref_h, ref_w = (float(v) for v in reference_mm)
    zy = min(max(1.0, H * sy / ref_h), max(1.0, H / size), MAX_ZOOM)
    zx = min(max(1.0, W * sx / ref_w), max(1.0, W / size), MAX_ZOOM)
    if not (np.isfinite(zy) and np.isfinite(zx)) or max(zy, zx) < MIN_ZOOM:
        return None
    return (zy, zx), (max(size, int(round(size * zy))), max(size, int(round(size * zx))))


def zoom_window(first: np.ndarray, grid: tuple[int, int], size: int) -> tuple[int, int] | None:
    """Top-left (row, column) on ``grid`` of the S x S window centred on the gland of the first
    pass's (T, S, S) probabilities: the weighted median, per axis, of its pixels at p >= 0.5 over
    the sweep (of all its probability where fewer than ``MIN_GLAND_PIXELS`` are), which a few stray
    false positives do not pull as a bounding box's centre would. None when it found nothing."""
    from .confidence import MIN_GLAND_PIXELS

    mass = (first >= 0.5).sum(axis=0).astype(np.float64)
    if mass.sum() < MIN_GLAND_PIXELS:
        mass = first.sum(axis=0, dtype=np.float64)
    if not mass.sum() > 0:
        return None

    def median(w):
        c = np.cumsum(w)
        return (int(np.searchsorted(c, 0.5 * c[-1])) + 0.5) / len(w)  # a fraction of the frame

    gy, gx = grid
    a = int(np.clip(round(median(mass.sum(axis=1)) * gy - size / 2), 0, gy - size))
    b = int(np.clip(round(median(mass.sum(axis=0)) * gx - size / 2), 0, gx - size))
    return a, b


def predict_probabilities(model: SegmentationModel, sweep, *, batch_size: int = 32,
                          temporal_sigma: float = DEFAULT_TEMPORAL_SIGMA, mirror: bool = DEFAULT_MIRROR,
                          zoom: bool = DEFAULT_ZOOM, progress=None) -> np.ndarray:
    """Prostate probability of every pixel of every frame.

    Args:
        model: from ``load_segmentation_model``.
        sweep: a :class:`dc2core.sweep.Sweep` (frames (T, H, W); ``field`` used when known).
        batch_size: frames per forward pass.
        temporal_sigma: Gaussian sigma in frames along the sweep (0 = none).
        mirror: average with the network's probabilities of the laterally mirrored frames
            (:data:`DEFAULT_MIRROR`); False runs the network once.
        progress: optional :class:`dc2core.progress.Progress` (stage ``"segment"``).

    Returns:
        (T, H, W) float32 in [0, 1], the frames' own geometry; 0 outside ``sweep.field``.
    """
    return np.asarray(predict_frame_probabilities(model, sweep, batch_size=batch_size, temporal_sigma=temporal_sigma,
                                                  mirror=mirror, zoom=zoom, progress=progress))


def predict_frame_probabilities(model: SegmentationModel, sweep, *, batch_size: int = 32,
                                temporal_sigma: float = DEFAULT_TEMPORAL_SIGMA, mirror: bool = DEFAULT_MIRROR,
                                zoom: bool = DEFAULT_ZOOM, progress=None, threads: int | None = None) -> FrameProbabilities:
    """:func:`predict_probabilities` without the resize back: a :class:`FrameProbabilities`
    ((T, S, S) at the network's resolution, 4 S^2 bytes a frame instead of 4 H W; zoomed, (T, Gy,
    Gx)). ``zoom``: the second, zoomed pass of :data:`DEFAULT_ZOOM` for frames coarser than the
    model's training frames. ``threads``: the ONNX Runtime threads of a model it runs (torch's
    are set by the caller)."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if temporal_sigma is not None and (not np.isfinite(temporal_sigma) or temporal_sigma < 0):
        raise ValueError(f"temporal_sigma must be a finite number >= 0 (frames), got {temporal_sigma}")
    cfg = model.config
    S = cfg.size
    placeholder = bool(sweep.meta.get("spacing_placeholder"))
    plan = zoom_grid(sweep.shape, sweep.spacing, reference_extent_mm(model), S) if zoom and not placeholder else None
    passes = 2 if plan is not None else 1
    t = sweep.n_frames
    if progress is not None:
        progress.stage("segment", total=passes * t)
    with _network(model, threads) as forward:
        def run(grid=None, window=(0, 0), done=0):
            x = network_input(sweep.frames, cfg, sweep.field, grid=grid, window=window)
            tex = None
            if cfg.texture_mm is not None:
                tex = texture_map(sweep.frames, sweep.spacing, cfg, sweep.field, size=grid)
                if grid is not None:
                    tex = np.ascontiguousarray(tex[:, window[0]:window[0] + S, window[1]:window[1] + S])
            small = np.empty((t, S, S), dtype=np.float32)
            for start in range(0, t, batch_size):
                idx = np.arange(start, min(t, start + batch_size))
                batch = stack_input(x, idx, cfg, tex)
                p = forward(batch)
                if mirror:  # every channel (the neighbours, the texture) is mirrored with the frame
                    p = 0.5 * (p + forward(np.ascontiguousarray(batch[..., ::-1]))[..., ::-1])
                small[idx] = p
                if progress is not None:
                    progress.update(done + int(idx[-1]) + 1, passes * t)
            small = smooth_along_sweep(small, temporal_sigma or 0.0)
            return np.clip(small, 0.0, 1.0, out=small)

        small = run()
        if plan is None:
            return FrameProbabilities(small, sweep.shape, sweep.field)
        (zy, zx), grid = plan
        window = zoom_window(small, grid, S)
        if window is None:  # nothing found to zoom to: the first pass stands
            if progress is not None:
                progress.update(passes * t, passes * t)
            return FrameProbabilities(small, sweep.shape, sweep.field)
        inner = run(grid, window, done=t)
    a, b = window
    full = np.zeros((t, *grid), dtype=np.float32)
    full[:, a:a + S, b:b + S] = inner
    H, W = sweep.shape
    px = [a * H / grid[0], (a + S) * H / grid[0], b * W / grid[1], (b + S) * W / grid[1]]
    info = {"factor": [round(zy, 3), round(zx, 3)], "grid": [int(grid[0]), int(grid[1])],
            "window_px": [int(round(v)) for v in px], "agreement": pass_agreement(small, full)}
    return FrameProbabilities(full, sweep.shape, sweep.field, info)


def pass_agreement(first: np.ndarray, zoomed: np.ndarray, *, chunk: int = 64) -> float | None:
    """Dice, over the whole sweep, of the gland (p >= 0.5) of the first pass's (T, S, S)
    probabilities, resized to the zoomed pass's (T, Gy, Gx) grid, and of the zoomed pass's: how
    much the two looks at the frames agree (None when neither found a gland)."""
    both = total = 0
    for s in range(0, first.shape[0], chunk):
        one = resize_frames(first[s:s + chunk], zoomed.shape[1:]) >= 0.5
        two = zoomed[s:s + chunk] >= 0.5
        both += int(np.count_nonzero(one & two))
        total += int(np.count_nonzero(one)) + int(np.count_nonzero(two))
    return round(2.0 * both / total, 4) if total else None


@contextmanager
def _network(model: SegmentationModel, threads: int | None):
    """A function (B, C, S, S) float32 -> (B, S, S) float32 probabilities of ``model``: ONNX Runtime
    (``threads``), or torch in inference mode with the network in eval mode (restored after)."""
    if model.net is None:  # ONNX Runtime (dc2core.onnx_inference)
        def forward(batch):
            logits = model.onnx.run(batch, threads=threads)[:, 0]
            return 0.5 * (1.0 + np.tanh(0.5 * logits))  # the sigmoid, without overflow

        yield forward
        return
    from ..runtime import setup_torch

    torch = setup_torch()
    net, dev = model.net, model.device
    was_training = net.training
    net.eval()
    try:
        with torch.inference_mode():
            yield lambda batch: torch.sigmoid(net(torch.from_numpy(batch).to(dev)))[:, 0].float().cpu().numpy()
    finally:
        net.train(was_training)


def segment_sweep(model: SegmentationModel, sweep, **kwargs) -> np.ndarray:
    """``predict_probabilities`` with the project defaults -> (T, H, W) float32 (the pipeline itself
    uses ``predict_frame_probabilities``: no resize back).

    Threshold (0.5) and 3D cleanup belong to ``dc2core.compounding.compound_masks``.
    """
    return predict_probabilities(model, sweep, **kwargs)


def area_jitter(masks: np.ndarray, *, reference: np.ndarray | None = None) -> float:
    """Slice-to-slice jitter of a (T, H, W) binary (or probability, >= 0.5) stack.

    Without ``reference``: ``mean_t |A_t - A_(t-1)| / mean_t A_t`` over consecutive frames
    (areas in pixels). A real prostate's area changes along a sweep too, so with a
    ``reference`` stack (the true masks) the jitter of the area *error* is returned instead:
    ``mean_t |E_t - E_(t-1)| / mean_t R_t`` with ``E_t = A_t - R_t``, which is 0 for a
    prediction whose error is steady and grows with frame-to-frame flicker.
    0 for fewer than 2 frames or no foreground.
    """
    def areas(m):
        m = np.asarray(m)
        m = m >= 0.5 if m.dtype != bool else m
        return m.reshape(m.shape[0], -1).sum(axis=1).astype(np.float64)

    a = areas(masks)
    if reference is None:
        ref, err = a, a
    else:
        ref = areas(reference)
        if ref.shape != a.shape:
            raise ValueError(f"reference must have {a.shape[0]} frames like masks, got {ref.shape[0]}")
        err = a - ref
    if a.size < 2 or ref.mean() <= 0:
        return 0.0
    return float(np.abs(np.diff(err)).mean() / ref.mean())
