"""Motion model files: one ``.safetensors`` with weights and everything needed to run them.

The safetensors metadata holds one key, ``"dc2"``, a JSON object::

    {"format": "dc2-motion-model", "format_version": 1,
     "motion_convention": "inv(F_i)@F_(i+1), sxyz-deg, v1",
     "config": {...Config.to_dict()...},          # preset, model (N, S, ...), train, preprocess
     "label_scale": [6 floats, mm mm mm deg deg deg],
     "training_data": {...ranges of spacing / depth / network pixel size...},
     "provenance": {"data", "epochs", "metrics", "date", "machine", ...}}

Resume state (optimizer, scheduler, epoch, step, best metric) lives in a separate
``last.pt`` of plain tensors and numbers, read with ``torch.load(weights_only=True)``.
Files are written to a temporary name and renamed, so a kill never leaves half a file.
"""
from __future__ import annotations

import json
import os
import platform
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ModelError

FORMAT = "dc2-motion-model"
FORMAT_VERSION = 1
MOTION_CONVENTION = "inv(F_i)@F_(i+1), sxyz-deg, v1"
BUNDLED = Path(__file__).parent / "weights" / "dc2net_small.safetensors"


def bundled_fallback(path) -> Path:
    """``path``, or where it does not exist and names a bundled file as the docs write it (relative to
    the repository root, ``dc2core/weights/NAME``, or the bare ``NAME``), the installed one: so that
    a command copied from the docs works from any folder. Any other path is returned as it is (its
    loader says it is missing)."""
    p = Path(path)
    if p.exists() or p.is_absolute():
        return p
    installed = BUNDLED.parent / p.name
    if installed.is_file() and (len(p.parts) == 1 or p.parts[-3:-1] == ("dc2core", "weights")):
        return installed
    return p


def machine_description() -> str:
    return f"{platform.node() or 'unknown'} ({platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()})"


def _atomic_write(path: Path, write):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(str(tmp))
        from .io.outputs import umask_mode

        umask_mode(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def save_model(path, net, config, *, label_scale, training_data=None, provenance=None) -> Path:
    """Write ``net``'s weights with ``config`` (a :class:`dc2core.config.Config`) to ``path``."""
    from safetensors.torch import save_file

    net = getattr(net, "module", net)  # unwrap DDP
    scale = np.asarray(label_scale, dtype=np.float64)
    if scale.shape != (6,) or not np.all(np.isfinite(scale)) or (scale <= 0).any():
        raise ModelError(f"label_scale must be 6 positive numbers, got {label_scale!r}")
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "motion_convention": MOTION_CONVENTION,
            "config": config.to_dict(), "label_scale": scale.tolist(), "training_data": training_data or {},
            "provenance": provenance or {}}
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in net.state_dict().items()}
    _atomic_write(Path(path), lambda p: save_file(tensors, p, metadata={"dc2": json.dumps(meta)}))
    return Path(path)


def _check_meta(raw, path) -> dict:
    """The DC2 metadata JSON of a motion-model file, validated; ModelError if foreign."""
    if raw is None:
        raise ModelError("safetensors file without DC2 metadata: not a DC2 motion model", path=path)
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError as e:
        raise ModelError(f"DC2 metadata is not valid JSON: {e}", path=path) from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        got = meta if not isinstance(meta, dict) else (meta.get("format"), meta.get("format_version"))
        raise ModelError(f"unsupported model format {got!r} (this DC2 reads {FORMAT} v{FORMAT_VERSION})", path=path)
    if meta.get("motion_convention") != MOTION_CONVENTION:
        raise ModelError(f"model uses motion convention {meta.get('motion_convention')!r}, "
                         f"this DC2 uses {MOTION_CONVENTION!r}", path=path)
    return meta


def read_model_file(path) -> tuple[dict, dict]:
    """Path -> (metadata dict, state_dict of CPU tensors); ModelError if corrupt or foreign."""
    from safetensors import safe_open

    path = bundled_fallback(path)
    if not path.is_file():
        raise ModelError("model file not found", path=path)
    if path.suffix.lower() == ".json":
        raise ModelError("a .json estimator (a fitted classical, registered or blended model) has no network weights "
                         "to start from: give a network's .safetensors", path=path)
    try:
        with safe_open(str(path), framework="pt") as fh:
            raw = (fh.metadata() or {}).get("dc2")
            state = {k: fh.get_tensor(k) for k in fh.keys()}
    except Exception as e:  # noqa: BLE001 - safetensors raises several types for corrupt files
        raise ModelError(f"not a readable safetensors model file ({type(e).__name__}: {e})", path=path) from e
    return _check_meta(raw, path), state


def read_model_meta(path) -> dict:
    """The metadata of a motion-model file, without its tensors and without torch."""
    from .onnx_inference import safetensors_header

    return _check_meta((safetensors_header(path).get("__metadata__") or {}).get("dc2"), Path(path))


class _Windows:
    """What both motion-model classes share: N and S from the config, and the window check."""

    @property
    def n_frames(self) -> int:
        return self.config.model.n_frames

    @property
    def size(self) -> int:
        return self.config.model.size

    def _check_windows(self, shape) -> None:
        if len(shape) != 5 or tuple(shape[1:]) != (1, self.n_frames, self.size, self.size):
            raise ModelError(f"this model takes (B, 1, {self.n_frames}, {self.size}, {self.size}) windows, "
                             f"got {tuple(shape)}", path=self.path)


@dataclass
class MotionModel(_Windows):
    """A loaded motion network with its configuration.

    Attributes:
        net: the ``nn.Module`` in eval mode on ``device``.
        config: the :class:`dc2core.config.Config` it was trained with.
        label_scale: (6,) mm, mm, mm, deg, deg, deg per normalised output unit.
        training_data: ranges of the training sweeps' geometry (for input checks).
        provenance: data, epochs, metrics, date, machine.
        path: the file it came from (None if built in memory).
    """

    net: object
    config: object
    label_scale: np.ndarray
    device: object = "cpu"
    training_data: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)
    path: Path | None = None
    backend: str = "torch"
    backend_note: str | None = None  # why not ONNX Runtime (load_inference_model), None if torch was chosen

    def predict(self, windows) -> np.ndarray:
        """(B, 1, N, S, S) float32 array or tensor -> (B, 6) mean motion [mm, deg]."""
        import torch

        x = torch.as_tensor(windows, dtype=torch.float32)
        self._check_windows(x.shape)
        x = x.to(self.device)
        from .models import use_channels_last

        if use_channels_last(self.config.model, self.device):
            x = x.contiguous(memory_format=torch.channels_last_3d)
        with torch.inference_mode():
            if self.device.type == "cuda":
                with torch.autocast("cuda", dtype=torch.bfloat16):
                    out = self.net(x).motion
            else:
                out = self.net(x).motion
        return out.float().cpu().numpy().astype(np.float64) * self.label_scale


@dataclass
class OnnxMotionModel(_Windows):
    """A motion network run by ONNX Runtime (:mod:`dc2core.onnx_inference`), with the same
    attributes and :meth:`predict` as :class:`MotionModel` but no torch module."""

    session: object
    config: object
    label_scale: np.ndarray
    training_data: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)
    path: Path | None = None
    device: str = "cpu"
    backend: str = "onnxruntime"

    def predict(self, windows) -> np.ndarray:
        """(B, 1, N, S, S) float32 array -> (B, 6) mean motion [mm, deg]."""
        x = np.ascontiguousarray(windows, dtype=np.float32)
        self._check_windows(x.shape)
        out = self.session.run(None, {self.session.get_inputs()[0].name: x})[0]
        return out.astype(np.float64) * self.label_scale


def _model_parts(meta: dict, path):
    from .config import Config

    try:
        cfg = Config.from_dict(meta["config"])
        scale = np.asarray(meta["label_scale"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as e:
        raise ModelError(f"model configuration is invalid: {e}", path=path) from e
    if scale.shape != (6,) or (scale <= 0).any():
        raise ModelError(f"label_scale must be 6 positive numbers, got {meta.get('label_scale')!r}", path=path)
    return cfg, scale


def model_from_state(meta: dict, state: dict, *, device="cpu", path=None) -> MotionModel:
    """Build the network of ``meta["config"]`` and load ``state``; ModelError on mismatch."""
    from .models import build_model
    from .runtime import resolve_device, setup_torch

    torch = setup_torch()
    cfg, scale = _model_parts(meta, path)
    net = build_model(cfg.model)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ModelError(f"weights do not fit the network described by the file's config: {e}", path=path) from e
    dev = resolve_device(device) if not isinstance(device, torch.device) else device
    net = net.to(dev).eval()
    from .models import use_channels_last

    if use_channels_last(cfg.model, dev):
        net = net.to(memory_format=torch.channels_last_3d)
    return MotionModel(net=net, config=cfg, label_scale=scale, device=dev, training_data=meta.get("training_data", {}),
                       provenance=meta.get("provenance", {}), path=None if path is None else Path(path))


def _as_asked(model, n_frames, size, path):
    """``model``, or ModelError when it is for another N or S than asked for (None: any)."""
    if n_frames is not None and model.n_frames != n_frames:
        raise ModelError(f"model takes N={model.n_frames} frames, N={n_frames} was asked for", path=path)
    if size is not None and model.size != size:
        raise ModelError(f"model takes S={model.size} pixels, S={size} was asked for", path=path)
    return model


def load_motion_model(path=None, device="cpu", *, n_frames: int | None = None, size: int | None = None) -> MotionModel:
    """Load a motion model file (None = the bundled ``dc2core/weights/dc2net_small.safetensors``).

    Args:
        path: a ``.safetensors`` written by ``dc2 train``, or None.
        device: "cpu", "cuda", ... (see :func:`dc2core.runtime.resolve_device`).
        n_frames, size: when given, refuse a model for another N or S.

    Raises:
        ModelError: file missing, corrupt, foreign, or for another N / S.
    """
    if path is None:
        path = BUNDLED
        if not path.is_file():
            raise ModelError("no bundled motion model is installed yet; train one with "
                             "`dc2 train --data DATASET_DIR --preset small --out RUN_DIR` and pass "
                             "RUN_DIR/best.safetensors as the model", path=path)
    meta, state = read_model_file(path)
    model = model_from_state(meta, state, device=device, path=path)
    return _as_asked(model, n_frames, size, path)


def load_inference_model(path=None, device="auto", *, n_frames: int | None = None, size: int | None = None):
    """The motion model to run: an :class:`OnnxMotionModel` when the CPU is the device and a
    matching ONNX export lies beside the file (:mod:`dc2core.onnx_inference`; torch is then never
    imported), else :func:`load_motion_model` on ``device``. Same arguments and errors; the
    returned model's ``backend`` says which ("onnxruntime" or "torch") and, for torch,
    ``backend_note`` why not ONNX (None when torch was chosen)."""
    from .onnx_inference import session_or_reason

    p = BUNDLED if path is None else bundled_fallback(path)
    if not p.is_file():
        return load_motion_model(path, device=device)  # its error names what is missing
    sess, why = session_or_reason(p, device)
    if sess is None:
        from .runtime import resolve_device

        model = load_motion_model(p, device=resolve_device(device), n_frames=n_frames, size=size)
        model.backend_note = why
        return model
    meta = read_model_meta(p)
    cfg, scale = _model_parts(meta, p)
    model = OnnxMotionModel(session=sess, config=cfg, label_scale=scale, training_data=meta.get("training_data", {}),
                            provenance=meta.get("provenance", {}), path=p)
    return _as_asked(model, n_frames, size, p)


def save_resume_state(path, *, net, optimizer, scheduler, epoch: int, step: int, best: float,
                      extra: dict | None = None) -> Path:
    """``last.pt``: model + optimizer + scheduler state, position (epoch, step done) and best metric."""
    import torch

    net = getattr(net, "module", net)
    state = {"model": {k: v.detach().cpu() for k, v in net.state_dict().items()},
             "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
             "epoch": int(epoch), "step": int(step), "best": float(best),
             "torch_rng": torch.get_rng_state(), "extra": json.dumps(extra or {})}
    _atomic_write(Path(path), lambda p: torch.save(state, p))
    return Path(path)


def load_resume_state(path) -> dict:
    """Read ``last.pt`` (``weights_only=True``); ModelError if corrupt."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise ModelError("no resume state (last.pt) in the run folder", path=path)
    try:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
        state["extra"] = json.loads(state.get("extra", "{}"))
        for k in ("model", "optimizer", "scheduler", "epoch", "step", "best"):
            state[k]  # noqa: B018 - presence check
    except Exception as e:  # noqa: BLE001 - torch raises many types for corrupt pickles
        raise ModelError(f"resume state is corrupt or foreign ({type(e).__name__}: {e})", path=path) from e
    return state
