"""Per-frame prostate probabilities for a sweep, and how steady they are along it.

``predict_frame_probabilities`` runs the network on every frame (with its neighbours as
channels), and by default again on the laterally mirrored frames, and averages the two
(:data:`DEFAULT_MIRROR`); it optionally smooths the probabilities along the sweep with a Gaussian
over time: a :class:`FrameProbabilities`, kept at the network's resolution. ``predict_probabilities``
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
        small: (T, S, S) float32 in [0, 1], the network's output (smoothed along the sweep).
        frame_shape: (H, W) of the frames they stand for.
        field: (H, W) bool imaging field, or None.

    ``np.asarray(p)`` gives the (T, H, W) float32 full-frame probabilities (bilinear resize,
    0 outside the field), what :func:`predict_probabilities` returns; ``shape`` and ``dtype``
    are theirs, so it stands in for that array (e.g. in :func:`dc2core.evaluation.mask_metrics`).
    """

    small: np.ndarray
    frame_shape: tuple[int, int]
    field: np.ndarray | None = None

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


def network_input(frames: np.ndarray, cfg, field=None, *, chunk: int = 32) -> np.ndarray:
    """(T, H, W) frames -> (T, S, S) float32: ``resize_frames(normalise_frames(frames))``, the
    network's input, in chunks (a long sweep is never copied whole as float32).

    For uint8 frames the normalisation (a function of the pixel value alone) is a 256-entry
    table built by ``normalise_frames`` itself and applied with ``cv2.LUT``: the same float32
    values, about ten times faster than dividing and clipping every pixel.
    """
    import cv2

    t = frames.shape[0]
    scale = sweep_scale(frames, cfg, field)
    lut = None
    if frames.dtype == np.uint8:
        lut = normalise_frames(np.arange(256, dtype=np.uint8).reshape(1, 1, 256), cfg, scale=scale).reshape(1, 256)
    x = np.empty((t, cfg.size, cfg.size), dtype=np.float32)
    for start in range(0, t, chunk):
        part = frames[start:start + chunk]
        if lut is not None:
            norm = np.empty(part.shape, np.float32)
            for i in range(len(part)):
                norm[i] = cv2.LUT(part[i], lut)
        else:
            norm = normalise_frames(part, cfg, scale=scale)
        x[start:start + len(part)] = resize_frames(norm, cfg.size)
    return x


def predict_probabilities(model: SegmentationModel, sweep, *, batch_size: int = 32,
                          temporal_sigma: float = DEFAULT_TEMPORAL_SIGMA, mirror: bool = DEFAULT_MIRROR,
                          progress=None) -> np.ndarray:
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
                                                  mirror=mirror, progress=progress))


def predict_frame_probabilities(model: SegmentationModel, sweep, *, batch_size: int = 32,
                                temporal_sigma: float = DEFAULT_TEMPORAL_SIGMA, mirror: bool = DEFAULT_MIRROR,
                                progress=None, threads: int | None = None) -> FrameProbabilities:
    """:func:`predict_probabilities` without the resize back: a :class:`FrameProbabilities`
    ((T, S, S) at the network's resolution, 4 S^2 bytes a frame instead of 4 H W). ``threads``:
    the ONNX Runtime threads of a model it runs (torch's are set by the caller)."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if temporal_sigma is not None and (not np.isfinite(temporal_sigma) or temporal_sigma < 0):
        raise ValueError(f"temporal_sigma must be a finite number >= 0 (frames), got {temporal_sigma}")
    cfg = model.config
    t = sweep.n_frames
    x = network_input(sweep.frames, cfg, sweep.field)
    tex = texture_map(sweep.frames, sweep.spacing, cfg, sweep.field) if cfg.texture_mm is not None else None
    small = np.empty((t, cfg.size, cfg.size), dtype=np.float32)
    if progress is not None:
        progress.stage("segment", total=t)
    with _network(model, threads) as forward:
        for start in range(0, t, batch_size):
            idx = np.arange(start, min(t, start + batch_size))
            batch = stack_input(x, idx, cfg, tex)
            p = forward(batch)
            if mirror:  # every channel (the neighbours, the texture) is mirrored with the frame
                p = 0.5 * (p + forward(np.ascontiguousarray(batch[..., ::-1]))[..., ::-1])
            small[idx] = p
            if progress is not None:
                progress.update(int(idx[-1]) + 1, t)
    small = smooth_along_sweep(small, temporal_sigma or 0.0)
    return FrameProbabilities(np.clip(small, 0.0, 1.0, out=small), sweep.shape, sweep.field)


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
