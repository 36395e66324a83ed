"""Motion estimators behind one protocol, and the one registry that finds them.

Every way DC2 estimates probe motion from images (DC2-Net and its ablations, the learned
baselines, linear motion, speckle decorrelation, and any later method) is a
:class:`MotionEstimator`: ``predict(sweep) -> MotionEstimate`` ((T-1, 6) motion, mm/deg, and
per-gap std where the method has one) plus ``describe() -> dict``. ``dc2 reconstruct``,
``dc2 batch``, ``dc2 evaluate``, the benchmarks and the Slicer module all get theirs from
:func:`load_estimator` (a file or the bundled model) or :func:`fit_estimator` (a classical
method fitted on tracked sweeps), so one ``--model FILE`` works everywhere:

- ``*.safetensors``: a motion network written by ``dc2 train`` -> :class:`LearnedEstimator`;
- ``*.json``: a fitted classical estimator (``{"kind": "linear" | "decorrelation" |
  "registration" | "hybrid", ...}``), written by ``dc2 evaluate --method ...``, ``dc2 calibrate``
  or :meth:`save`; ``{"kind": "speckle-net", "weights": "NET.safetensors", ...}``: the learned
  out-of-plane model on native-resolution patches (:mod:`dc2core.estimators.speckle_net`,
  written by ``dc2 train-speckle`` and ``dc2 calibrate --base``); or ``{"kind": "registered", "base": FILE}``: ``FILE``'s out-of-plane motion
  with in-plane motion by registration (:mod:`dc2core.estimators.registered`); or ``{"kind": "blend",
  "members": [...]}``: the weighted mean of other estimators' motion, for a probe nobody calibrated
  (:mod:`dc2core.estimators.blend`; the bundled ``dc2net_speckle_blend.json``).

The default (no file) is :data:`DEFAULT`: the bundled DC2-Net with registration in-plane.
"""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import DC2Error, DeviceError, FileFormatError
from .base import MotionEstimate, MotionEstimator, motion_estimate
from .blend import BlendEstimator
from .classical import LinearMotion, SpeckleDecorrelation
from .learned import LearnedEstimator
from .hybrid import HybridEstimator
from .registered import RegisteredEstimator
from .registration import RegistrationEstimator
from .speckle_net import SpeckleNetEstimator

__all__ = ["MotionEstimate", "MotionEstimator", "motion_estimate", "LearnedEstimator", "LinearMotion",
           "SpeckleDecorrelation", "RegistrationEstimator", "HybridEstimator",
           "RegisteredEstimator", "SpeckleNetEstimator", "BlendEstimator", "DEFAULT", "FITTED_KINDS", "load_estimator", "fit_estimator", "estimator_suffixes"]

#: Estimators fitted on tracked sweeps and stored as JSON, by their ``kind``.
FITTED_KINDS = {"linear": LinearMotion, "decorrelation": SpeckleDecorrelation, "registration": RegistrationEstimator,
                "hybrid": HybridEstimator}


#: The estimator of ``--model`` left out: the bundled DC2-Net (``dc2net_small.safetensors``) for
#: the out-of-plane motion, registration for the in-plane motion.
DEFAULT = Path(__file__).resolve().parent.parent / "weights" / "dc2net_small_registered.json"


def estimator_suffixes() -> tuple[str, ...]:
    """File suffixes :func:`load_estimator` takes."""
    return (".safetensors", ".json")


def _load_json(path: Path, **network):
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise FileFormatError(f"cannot read a motion estimator: {e}", path=path) from e
    kind = d.get("kind") if isinstance(d, dict) else None
    kinds = sorted([*FITTED_KINDS, RegisteredEstimator.kind, SpeckleNetEstimator.kind, BlendEstimator.kind])
    if kind not in kinds:
        raise FileFormatError(f"expected a motion-estimator JSON with kind in {kinds}, found {kind!r}", path=path)
    try:
        if kind in (RegisteredEstimator.kind, BlendEstimator.kind):
            cls = RegisteredEstimator if kind == RegisteredEstimator.kind else BlendEstimator
            est = cls.from_dict(d, folder=path.parent, **network)
            est.path = str(path)
        elif kind == SpeckleNetEstimator.kind:
            est = SpeckleNetEstimator.from_dict(d, folder=path.parent)
            est.path = str(path)
        else:
            est = FITTED_KINDS[kind].from_dict(d)
    except (DC2Error, TypeError, ValueError) as e:
        if isinstance(e, (FileFormatError, DeviceError)):  # (a missing GPU is not the file's fault)
            raise
        raise FileFormatError(str(e), path=path) from e
    if d.get("uncertainty") is not None:  # a drift band calibrated for this estimator (dc2core.uncertainty)
        from ..uncertainty import DriftModel

        est.uncertainty = DriftModel.from_dict(d["uncertainty"], path=path)
    return est


def load_estimator(source=None, *, device="cpu", stride: int = 1, batch_size: int = 16) -> MotionEstimator:
    """The estimator of a file, an object, or the bundled model.

    Args:
        source: None (:data:`DEFAULT`: the bundled DC2-Net, registration in-plane), a path (``.safetensors`` network, ``.json`` fitted
            classical estimator), a loaded :class:`dc2core.checkpoint.MotionModel`, or an object
            that already follows the protocol (returned as it is).
        device: where a network runs ("cpu", "cuda", "cuda:N", "auto").
        stride, batch_size: sliding-window settings of a network (unused by classical methods).

    Raises:
        ModelError / FileFormatError: the file is missing, corrupt or of an unknown kind.
    """
    from ..checkpoint import MotionModel, OnnxMotionModel

    if isinstance(source, (MotionModel, OnnxMotionModel)):
        return LearnedEstimator(source, stride=stride, batch_size=batch_size)
    if source is not None and not isinstance(source, (str, Path)):
        if isinstance(source, MotionEstimator):
            return source
        raise DC2Error(f"a motion estimator must be a file path, a MotionModel or follow the MotionEstimator "
                       f"protocol, got {type(source).__name__}")
    from ..checkpoint import bundled_fallback

    if source is not None:
        source = bundled_fallback(source)  # dc2core/weights/NAME, as the docs write it, from any folder
    if source is None or Path(source).suffix.lower() == ".json":
        p = DEFAULT if source is None else Path(source)
        if not p.is_file():
            raise FileFormatError("motion estimator file not found", path=p)
        return _load_json(p, device=device, stride=stride, batch_size=batch_size)
    from ..checkpoint import load_inference_model

    model = load_inference_model(source, device=device)  # ONNX Runtime on a CPU, when exported
    return LearnedEstimator(model, stride=stride, batch_size=batch_size)


def fit_estimator(kind: str, train_sweeps) -> MotionEstimator:
    """Fit a classical estimator (``kind`` in :data:`FITTED_KINDS`) on tracked sweeps (any iterable)."""
    if kind not in FITTED_KINDS:
        raise DC2Error(f"unknown estimator kind {kind!r}; fitted kinds: {', '.join(sorted(FITTED_KINDS))}")
    est = FITTED_KINDS[kind]()
    est.fit(train_sweeps)
    return est
