"""The per-frame prostate segmentation network and its checkpoint file.

Network: MONAI's ``UNet`` (2D, residual units, batch norm), rebuilt in plain torch by :mod:`.unet`;
``in_channels = 2*context+1`` frames (t-context*step .. t+context*step, every ``context_step``
frames, edges replicated) resized to
``size x size``, plus one texture channel when ``texture_mm`` is set; one output channel: the
prostate logit. A few hundred thousand to a million parameters: a few MB.

Checkpoint: one safetensors file. The tensors are the network's ``state_dict``; the header
metadata key ``"dc2"`` holds JSON ``{"format": "dc2-segmentation", "version": 1,
"config": SegConfig, "provenance": {...}}``. Loading never unpickles anything.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ModelError

FORMAT = "dc2-segmentation"
#: The newest file version this dc2 reads. Version 2: the config may hold ``context_step`` and
#: ``texture_mm``, which a version-1 reader would ignore (it would feed adjacent frames to a model
#: trained on frames farther apart). A file that uses neither is still written as version 1.
VERSION = 2
#: Where the bundled model lives (may be absent in a fresh clone).
BUNDLED = Path(__file__).resolve().parent.parent / "weights" / "prostate_seg.safetensors"
#: ``dc2core.checkpoint.FORMAT``, spelt here so that loading a segmentation model stays light.
_MOTION_FORMAT = "dc2-motion-model"
#: The provenance keys of an init model that a fine-tuned model repeats (``init.provenance``).
_INIT_SUMMARY_KEYS = ("data", "n_train_sweeps", "n_train_patients", "n_train_frames", "seed", "epochs", "epoch",
                      "lr", "stopped_early")
TRAIN_HINT = ("train one with `dc2 train-segmentation --data DIR --out RUN` "
              "(DIR from `dc2 simulate-dataset`), see docs/segmentation.md")


@dataclass(frozen=True)
class SegConfig:
    """Everything needed to rebuild the network and feed it.

    Attributes:
        size: frames are resized to (size, size) pixels (anisotropic resize of the whole frame).
        context: neighbouring frames each side used as extra input channels (0 = single frame).
        context_step: frames between those neighbours (1, the default: adjacent frames, t-1, t,
            t+1; 3 with context 2: t-6, t-3, t, t+3, t+6, a view farther along the sweep).
        channels: UNet feature widths per level.
        strides: UNet down-sampling strides (len(channels) - 1 of them).
        num_res_units: residual units per UNet block.
        normalisation: ``"sweep_percentile"``: frames / (the sweep's ``percentile``-th
            intensity percentile inside the field), clipped to [0, clip].
        percentile: see ``normalisation``.
        clip: upper clip of normalised intensities.
        members: networks of this architecture whose probabilities are averaged (an ensemble
            made by :func:`ensemble_segmentation_models`); 1 = a single network.
        texture_mm: ``(smooth, window)`` mm: one more input channel, the centre frame's tissue
            texture at native resolution (:func:`.frames.texture_map`: the local standard
            deviation, over a Gaussian window of ``window`` mm, of ``log(1 + gray level)``
            smoothed over ``smooth`` mm); None (the default, the bundled model and every model
            before it): no such channel.
    """

    size: int = 96
    context: int = 1
    context_step: int = 1
    channels: tuple[int, ...] = (16, 32, 64, 128, 256)
    strides: tuple[int, ...] = (2, 2, 2, 2)
    num_res_units: int = 1
    normalisation: str = "sweep_percentile"
    percentile: float = 99.0
    clip: float = 2.0
    members: int = 1
    texture_mm: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        if self.texture_mm is not None:
            tex = tuple(float(v) for v in self.texture_mm)
            if len(tex) != 2 or not all(math.isfinite(v) and v > 0 for v in tex):
                raise ValueError(f"texture_mm must be two positive mm values (smooth, window), got {self.texture_mm!r}")
            object.__setattr__(self, "texture_mm", tex)
        object.__setattr__(self, "strides", tuple(int(s) for s in self.strides))
        if int(self.size) < 8:
            raise ValueError(f"size must be >= 8 pixels, got {self.size}")
        if int(self.context) < 0:
            raise ValueError(f"context must be >= 0 frames, got {self.context}")
        if int(self.context_step) < 1:
            raise ValueError(f"context_step must be >= 1 frame, got {self.context_step}")
        if len(self.channels) < 2 or len(self.strides) != len(self.channels) - 1:
            raise ValueError(f"need >= 2 channels and len(strides) == len(channels) - 1, "
                             f"got channels={self.channels}, strides={self.strides}")
        down = 1
        for s in self.strides:
            down *= s
        if int(self.size) % down:
            raise ValueError(f"size {self.size} must be divisible by the total stride {down}")
        if self.normalisation != "sweep_percentile":
            raise ValueError(f"normalisation must be 'sweep_percentile', got {self.normalisation!r}")
        if not 0 < float(self.percentile) <= 100 or float(self.clip) <= 0:
            raise ValueError(f"need 0 < percentile <= 100 and clip > 0, got {self.percentile}, {self.clip}")
        if int(self.members) < 1:
            raise ValueError(f"members must be >= 1 network, got {self.members}")

    @property
    def in_channels(self) -> int:
        return 2 * int(self.context) + 1 + (1 if self.texture_mm is not None else 0)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"], d["strides"] = list(self.channels), list(self.strides)
        if d["members"] == 1:
            del d["members"]  # a single network's header stays what older versions wrote and read
        if d["context_step"] == 1:
            del d["context_step"]  # likewise
        if d["texture_mm"] is None:
            del d["texture_mm"]  # likewise
        else:
            d["texture_mm"] = list(d["texture_mm"])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SegConfig":
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)


def build_network(cfg: SegConfig):
    """A fresh residual UNet for ``cfg``: (B, in_channels, S, S) -> (B, 1, S, S) logits.

    MONAI's ``UNet(spatial_dims=2, ..., norm="batch")`` rebuilt in plain torch
    (:class:`.unet.ResUNet2D`: the same state_dict, forward pass and initialisation), so that
    loading the model does not import MONAI (about 2 s).
    """
    from .unet import ResUNet2D, SegEnsemble

    if cfg.members > 1:
        return SegEnsemble([ResUNet2D(cfg.in_channels, 1, cfg.channels, cfg.strides, cfg.num_res_units)
                            for _ in range(cfg.members)])
    return ResUNet2D(cfg.in_channels, 1, cfg.channels, cfg.strides, cfg.num_res_units)


def ensemble_segmentation_models(models: list["SegmentationModel"]) -> "SegmentationModel":
    """One model that averages the probabilities of ``models`` (trained apart, e.g. with other
    seeds or augmentations): each pixel's logit is that of the mean of the members' sigmoids.

    The members must share their whole :class:`SegConfig` (input, architecture); each member's
    provenance is kept under ``provenance["members"]`` (with its file and SHA-256 when it has one).

    Raises:
        ModelError: fewer than two models, an ensemble among them, or configs that differ.
    """
    from dataclasses import replace

    from .unet import SegEnsemble

    if len(models) < 2:
        raise ModelError(f"an ensemble needs at least two models, got {len(models)}")
    first = models[0].config
    for m in models:
        if m.net is None:
            raise ModelError("an ensemble is made of torch networks (load the members with backend='torch')",
                             path=m.source)
        if m.config.members != 1:
            raise ModelError("a member is itself an ensemble: give its members instead", path=m.source)
        if m.config != first:
            mine, theirs = m.config.to_dict(), first.to_dict()
            diff = ", ".join(f"{k} {mine[k]} against {theirs[k]}" for k in theirs if mine.get(k) != theirs[k])
            raise ModelError(f"the members must share one config (input and architecture): {diff}", path=m.source)
    import copy

    net = SegEnsemble([copy.deepcopy(m.net).cpu() for m in models]).eval()
    members = []
    for m in models:
        rec = {"provenance": m.provenance}
        if m.source:
            rec.update(path=str(Path(m.source).resolve()), sha256=file_sha256(m.source))
        members.append(rec)
    return SegmentationModel(net=net, config=replace(first, members=len(models)), provenance={"members": members})


@dataclass
class SegmentationModel:
    """A network with its config and provenance (what ``load_segmentation_model`` returns)."""

    net: Any
    config: SegConfig
    provenance: dict[str, Any] = field(default_factory=dict)
    source: str | None = None
    onnx: "OnnxNetwork | None" = None  # set (and net None) when ONNX Runtime runs it

    @property
    def device(self):
        return "cpu" if self.net is None else next(self.net.parameters()).device

    @property
    def backend(self) -> str:
        return "torch" if self.net is not None else "onnxruntime"

    @property
    def n_parameters(self) -> int:
        if self.net is None:
            return self.onnx.n_parameters
        return int(sum(p.numel() for p in self.net.parameters()))


class OnnxNetwork:
    """A segmentation network's ONNX export (:mod:`dc2core.onnx_inference`): ``run(x, threads)``
    on (B, C, S, S) float32 frames -> (B, 1, S, S) logits, one session per thread count."""

    def __init__(self, session, source, n_parameters: int, *, threads: int | None = None):
        self.source, self.n_parameters = Path(source), int(n_parameters)
        self._sessions = {threads: session}

    def run(self, x, *, threads: int | None = None):
        import numpy as np

        from ..onnx_inference import open_session

        sess = self._sessions.get(threads)
        if sess is None:
            sess, why = open_session(self.source, threads=threads)
            if sess is None:
                raise ModelError(f"the ONNX export can no longer be used: {why}", path=self.source)
            self._sessions[threads] = sess
        return sess.run(None, {sess.get_inputs()[0].name: np.ascontiguousarray(x, dtype=np.float32)})[0]


def new_segmentation_model(cfg: SegConfig | None = None, *, seed: int = 0) -> SegmentationModel:
    """An untrained model, initialised reproducibly from ``seed``."""
    from ..runtime import setup_torch

    torch = setup_torch()
    cfg = cfg or SegConfig()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = build_network(cfg)
    return SegmentationModel(net=net, config=cfg, provenance={"init_seed": int(seed)})


def save_segmentation_model(model: SegmentationModel, path: str | Path, *, overwrite: bool = False,
                            provenance: dict[str, Any] | None = None) -> Path:
    """Write ``model`` as one safetensors file (atomic; refuses to replace unless ``overwrite``)."""
    from safetensors.torch import save_file

    from ..io.outputs import atomic_file

    prov = dict(model.provenance)
    prov.update(provenance or {})
    header = {"format": FORMAT, "version": file_version(model.config), "config": model.config.to_dict(),
              "provenance": prov}
    state = {k: v.detach().cpu().contiguous() for k, v in model.net.state_dict().items()}
    with atomic_file(path, overwrite=overwrite) as tmp:
        save_file(state, str(tmp), metadata={"dc2": json.dumps(header)})
    return Path(path)


def file_version(cfg: SegConfig) -> int:
    """The lowest file version that describes ``cfg``: 2 when it uses a key added after version 1
    (``context_step`` other than 1, ``texture_mm``), so that an older dc2 refuses the file instead
    of misreading it; 1 otherwise."""
    return 2 if cfg.context_step != 1 or cfg.texture_mm is not None else 1


def _config_of(meta: dict, path) -> tuple[SegConfig, dict]:
    """(config, header) of a checkpoint's safetensors metadata; ModelError if it is not ours."""
    try:
        if "dc2" not in meta:
            raise ValueError("the safetensors header has no 'dc2' metadata")
        header = json.loads(meta["dc2"])
        if isinstance(header, dict) and header.get("format") == _MOTION_FORMAT:
            raise ValueError(f"it is a DC2 motion model, format {_MOTION_FORMAT!r}, not {FORMAT!r}")
        if header.get("format") != FORMAT:
            raise ValueError(f"format is {header.get('format')!r}, expected {FORMAT!r}")
        if int(header.get("version", -1)) > VERSION:
            raise ValueError(f"version {header.get('version')} is newer than this dc2 ({VERSION})")
        return SegConfig.from_dict(header["config"]), header
    except (KeyError, ValueError, TypeError, AttributeError) as e:
        raise ModelError(f"not a DC2 segmentation model ({e})", path=path) from e


def _resolve(path) -> Path:
    if path is None:
        path = BUNDLED
        if not path.is_file():
            raise ModelError(f"no bundled segmentation model is installed; {TRAIN_HINT} and pass its "
                             f"best.safetensors, or copy it to {BUNDLED}", path=path)
    from ..checkpoint import bundled_fallback

    path = bundled_fallback(path)
    if not path.is_file():
        raise ModelError(f"segmentation model file not found; {TRAIN_HINT}", path=path)
    return path


def load_segmentation_model(path: str | Path | None = None, device="cpu", *, backend: str = "torch",
                            threads: int | None = None) -> SegmentationModel:
    """Load a segmentation checkpoint (``None`` = the bundled model), in eval mode.

    Args:
        backend: "torch" (a torch network: training, fine-tuning) or "auto" (inference: ONNX
            Runtime when ``device`` is the CPU and a matching export lies beside the file, see
            :mod:`dc2core.onnx_inference`; torch otherwise).
        threads: ONNX Runtime threads of the first session (what ``predict_frame_probabilities``
            is then called with; default every CPU).

    Raises:
        ModelError: the file is missing, not safetensors, not a DC2 segmentation model,
            or its tensors do not fit the config it declares.
    """
    path = _resolve(path)
    if backend == "auto":
        from ..onnx_inference import n_parameters, safetensors_header, session_or_reason

        sess, _ = session_or_reason(path, device, threads=threads)
        if sess is not None:
            head = safetensors_header(path)
            cfg, header = _config_of(head.get("__metadata__") or {}, path)
            return SegmentationModel(net=None, config=cfg, provenance=dict(header.get("provenance", {})),
                                     source=str(path), onnx=OnnxNetwork(sess, path, n_parameters(head), threads=threads))
    elif backend != "torch":
        raise ValueError(f"backend must be 'torch' or 'auto', got {backend!r}")
    from ..runtime import setup_torch

    setup_torch()  # the project's CPU settings before the first torch op
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # safetensors raises several types for damaged files
        raise ModelError(f"not a readable safetensors checkpoint ({type(e).__name__}: {e}); "
                         f"the file is corrupt or truncated", path=path) from e
    cfg, header = _config_of(meta, path)
    net = build_network(cfg)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        first = str(e).strip().splitlines()[0:3]
        raise ModelError(f"weights do not fit the declared config {cfg.to_dict()}: {' '.join(first)}",
                         path=path) from e
    from ..runtime import resolve_device

    net.to(resolve_device(device)).eval()
    return SegmentationModel(net=net, config=cfg, provenance=dict(header.get("provenance", {})), source=str(path))


def file_sha256(path: str | Path) -> str:
    """The hex SHA-256 of a file's bytes."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def fine_tuning_start(path: str | Path, *, config: SegConfig | None = None) -> SegmentationModel:
    """The model a fine-tuning run (``dc2 train-segmentation --init``) starts from.

    The network, its whole :class:`SegConfig` (size, context, channels, strides, residual units,
    normalisation) and its weights (batch-norm statistics included) come from ``path``. The
    returned provenance is only ``{"init": {"path", "sha256", "provenance"}}``: the file's
    absolute path, its SHA-256 and a summary of its own provenance (its data, epochs, seed...;
    the SHA-256 of its own init when it was itself fine-tuned), so the old run's other keys
    (``val``, ``stopped_early``) do not leak into the new one's files.

    Raises:
        ModelError: ``path`` is missing, corrupt, not a segmentation model (e.g. a motion
            model), or ``config`` is given and differs from the file's.
    """
    try:
        model = load_segmentation_model(path)
    except ModelError as e:
        raise ModelError(f"--init: {e}") from e
    if model.config.members > 1:
        raise ModelError(f"--init: the model is an ensemble of {model.config.members} networks; fine-tune one of "
                         f"its members (provenance['members'] names their files) and ensemble again", path=path)
    if config is not None and config != model.config:
        mine, theirs = config.to_dict(), model.config.to_dict()
        diff = ", ".join(f"{k} {theirs[k]} in the file, {mine[k]} asked for" for k in mine if mine[k] != theirs[k])
        raise ModelError(f"--init: the model's architecture comes from this file, and it differs from the "
                         f"config given: {diff}", path=path)
    prov = model.provenance
    summary = {k: prov[k] for k in _INIT_SUMMARY_KEYS if k in prov}
    if isinstance(prov.get("init"), dict) and "sha256" in prov["init"]:
        summary["init_sha256"] = prov["init"]["sha256"]
    record = {"path": str(Path(path).resolve()), "sha256": file_sha256(path), "provenance": summary}
    return SegmentationModel(net=model.net, config=model.config, provenance={"init": record}, source=str(path))
