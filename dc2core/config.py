"""Typed configuration of the motion network and its training, with presets.

Presets:

- ``paper``: 3D ResNeXt-50 32x4d (blocks [3, 4, 6, 3], cardinality 32), S = 224, N = 7,
  Adam lr 1e-4 decayed x0.9 every 5 epochs, batch 48, 100 epochs, loss weights 5/1/1,
  margin 0.25 (paper Sec. III and IV-B). Meant for a GPU.
- ``small``: one bottleneck block per stage, half widths, cardinality 16, S = 64, N = 7:
  about 2 M parameters, trains on a 2-core CPU (see docs/model.md for measured speeds).

``Config.from_toml(path, preset=...)`` reads a TOML file with ``[model]``, ``[train]`` and
``[preprocess]`` tables over a preset; ``Config.override(...)`` applies CLI options;
``to_dict``/``from_dict`` round-trip for checkpoints.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import NamedTuple

from .preprocess import PreprocessConfig

__all__ = ["ModelConfig", "TrainConfig", "PreprocessConfig", "Config", "METHODS", "MethodSpec",
           "preset", "PRESETS"]


class MethodSpec(NamedTuple):
    """What a method name means: attention block, loss terms used, forced N (or None)."""

    attention: bool
    corr: bool
    margin: bool
    n_frames: int | None


#: The DC2-Net family and its ablations (paper Table III). Other names are looked up
#: in ``dc2core.models.baseline_nets.BASELINES`` (trained with MSE + correlation).
METHODS = {
    "dc2net": MethodSpec(attention=True, corr=True, margin=True, n_frames=None),
    "dclnet": MethodSpec(attention=True, corr=True, margin=False, n_frames=None),
    "resnext": MethodSpec(attention=False, corr=False, margin=False, n_frames=None),
    "cnn3d_n2": MethodSpec(attention=False, corr=False, margin=False, n_frames=2),
}


#: Baselines of dc2core.models.baseline_nets that take exactly two frames (Prevost et al.'s 2D CNN and
#: its Siamese / multi-branch variants): N is forced to 2 for them, as for "cnn3d_n2".
TWO_FRAME_BASELINES = frozenset({"cnn2d", "siamese", "multibranch"})


def _check_fields(cls, d: dict, what: str):
    known = {f.name for f in fields(cls)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"unknown {what} settings {sorted(unknown)}; known: {sorted(known)}")


@dataclass(frozen=True)
class ModelConfig:
    """The network.

    Attributes:
        method: "dc2net", "dclnet", "resnext", "cnn3d_n2" or a baseline name.
        n_frames: N, frames per input segment (2..64).
        size: S, input side in pixels (must equal the preprocess size).
        blocks: bottleneck blocks per stage (paper: 3, 4, 6, 3).
        widths: grouped-conv width of each stage (ResNeXt-50 32x4d: 128, 256, 512, 1024);
            a stage outputs ``2 * width`` channels.
        stem_width: channels of the 7x7x7 stem convolution (64).
        cardinality: groups of the 3x3x3 convolution (32).
        attention: the attention block on the last stage (None = what ``method`` implies).
        channels_last: run in ``torch.channels_last_3d`` memory format (faster on CPU).
    """

    method: str = "dc2net"
    n_frames: int = 7
    size: int = 64
    blocks: tuple[int, ...] = (1, 1, 1, 1)
    widths: tuple[int, ...] = (64, 128, 256, 512)
    stem_width: int = 32
    cardinality: int = 16
    attention: bool | None = None
    channels_last: bool = True

    def __post_init__(self):
        object.__setattr__(self, "blocks", tuple(int(b) for b in self.blocks))
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        if not isinstance(self.method, str) or not self.method:
            raise ValueError(f"method must be a non-empty name, got {self.method!r}")
        spec = METHODS.get(self.method)
        fixed_n = spec.n_frames if spec is not None else (2 if self.method in TWO_FRAME_BASELINES else None)
        if fixed_n is not None and self.n_frames != fixed_n:
            object.__setattr__(self, "n_frames", fixed_n)
        if not (2 <= int(self.n_frames) <= 64):
            raise ValueError(f"n_frames (N) must be in 2..64, got {self.n_frames!r}")
        if int(self.size) < 16:
            raise ValueError(f"size (S) must be >= 16, got {self.size!r}")
        if len(self.blocks) != len(self.widths) or not self.blocks or min(self.blocks) < 1:
            raise ValueError(f"blocks and widths need one positive entry per stage, got {self.blocks} and {self.widths}")
        if self.cardinality < 1 or any(w % self.cardinality for w in self.widths):
            raise ValueError(f"every width {self.widths} must be divisible by cardinality {self.cardinality}")

    @property
    def use_attention(self) -> bool:
        if self.attention is not None:
            return bool(self.attention)
        spec = METHODS.get(self.method)
        return True if spec is None else spec.attention

    def to_dict(self) -> dict:
        d = asdict(self)
        d["blocks"], d["widths"] = list(self.blocks), list(self.widths)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        _check_fields(cls, d, "model")
        return cls(**d)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation and data settings (paper Sec. IV-B).

    Attributes:
        lr: initial Adam learning rate; lr_decay: factor applied every lr_decay_every epochs.
        batch_size: segments per optimisation step (per process under DDP).
        cases_per_batch: distinct sweeps per batch (case-wise batching for the correlation loss).
        epochs: total epochs.
        w_mse, w_corr, w_margin: loss weights lambda_1..3 (eq. 6); the method may switch terms off.
        margin: M of eq. 4 (in feature-distance units).
        reverse_aug: probability of playing a segment backwards (label from inverted motions).
        intensity_aug: random gain/offset of the normalised frames.
        mirror_aug: probability of mirroring a segment left-right (labels computed exactly
            for the reflected sweep; not in the paper, see docs/training.md).
        precise_bn_batches: before every validation, the BatchNorm running statistics are
            recomputed as plain averages over this many training batches (no augmentation),
            in train mode without gradients ("precise BN"); 0 keeps PyTorch's running averages.
        freeze_bn: BatchNorm layers keep the running statistics they start with (they normalise
            with them in training too, and are not recomputed): for fine-tuning a model on a few
            sweeps (``dc2 train --init``, ``dc2 calibrate --base``), whose statistics would
            otherwise be replaced by those of the few sweeps (docs/training.md).
        seed: seeds batch order, augmentation and initialisation.
        checkpoint_every: steps between resume checkpoints (last.pt) inside an epoch.
        val_stride: window stride for validation inference.
    """

    lr: float = 1e-4
    lr_decay: float = 0.9
    lr_decay_every: int = 5
    batch_size: int = 48
    cases_per_batch: int = 4
    epochs: int = 100
    w_mse: float = 5.0
    w_corr: float = 1.0
    w_margin: float = 1.0
    margin: float = 0.25
    reverse_aug: float = 0.0
    intensity_aug: bool = False
    mirror_aug: float = 0.0
    precise_bn_batches: int = 32
    freeze_bn: bool = False
    seed: int = 0
    checkpoint_every: int = 50
    val_stride: int = 1

    def __post_init__(self):
        if not self.lr > 0 or not 0 < self.lr_decay <= 1 or self.lr_decay_every < 1:
            raise ValueError(f"need lr > 0, 0 < lr_decay <= 1, lr_decay_every >= 1; got {self.lr}, {self.lr_decay}, {self.lr_decay_every}")
        if self.batch_size < 2 or self.cases_per_batch < 1 or self.cases_per_batch > self.batch_size:
            raise ValueError(f"need batch_size >= 2 and 1 <= cases_per_batch <= batch_size, got {self.batch_size}, {self.cases_per_batch}")
        if self.epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        if min(self.w_mse, self.w_corr, self.w_margin, self.margin) < 0:
            raise ValueError("loss weights and margin must be non-negative")
        if not 0 <= self.reverse_aug <= 1:
            raise ValueError(f"reverse_aug is a probability in [0, 1], got {self.reverse_aug}")
        if not 0 <= self.mirror_aug <= 1:
            raise ValueError(f"mirror_aug is a probability in [0, 1], got {self.mirror_aug}")
        if self.precise_bn_batches < 0:
            raise ValueError(f"precise_bn_batches must be >= 0, got {self.precise_bn_batches}")
        if self.checkpoint_every < 1 or self.val_stride < 1:
            raise ValueError("checkpoint_every and val_stride must be >= 1")

    def loss_weights(self, method: str) -> tuple[float, float, float]:
        """(w_mse, w_corr, w_margin) with the terms the method does not use set to 0."""
        spec = METHODS.get(method, MethodSpec(False, True, False, None))
        return (self.w_mse, self.w_corr if spec.corr else 0.0, self.w_margin if spec.margin else 0.0)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        _check_fields(cls, d, "train")
        return cls(**d)


@dataclass(frozen=True)
class Config:
    """Everything a training run needs; the checkpoint stores ``to_dict()``."""

    preset: str = "small"
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)

    def __post_init__(self):
        if self.model.size != self.preprocess.size:
            raise ValueError(f"model size S={self.model.size} differs from preprocess size {self.preprocess.size}")

    def to_dict(self) -> dict:
        return {"preset": self.preset, "model": self.model.to_dict(), "train": self.train.to_dict(),
                "preprocess": self.preprocess.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        unknown = set(d) - {"preset", "model", "train", "preprocess"}
        if unknown:
            raise ValueError(f"unknown config sections {sorted(unknown)}")
        return cls(preset=d.get("preset", "custom"), model=ModelConfig.from_dict(d.get("model", {})),
                   train=TrainConfig.from_dict(d.get("train", {})),
                   preprocess=PreprocessConfig.from_dict(d.get("preprocess", {})))

    def override(self, *, model: dict | None = None, train: dict | None = None,
                 preprocess: dict | None = None) -> "Config":
        """A copy with some fields replaced; ``model["size"]`` also sets the preprocess size."""
        model, train, preprocess = dict(model or {}), dict(train or {}), dict(preprocess or {})
        for d, cls, what in ((model, ModelConfig, "model"), (train, TrainConfig, "train"),
                             (preprocess, PreprocessConfig, "preprocess")):
            _check_fields(cls, d, what)
        if "size" in model and "size" not in preprocess:
            preprocess["size"] = model["size"]
        if "size" in preprocess and "size" not in model:
            model["size"] = preprocess["size"]
        return Config(preset=self.preset, model=replace(self.model, **model),
                      train=replace(self.train, **train), preprocess=replace(self.preprocess, **preprocess))

    @classmethod
    def from_toml(cls, path, *, preset: str = "small") -> "Config":
        """A preset overridden by the ``[model]``/``[train]``/``[preprocess]`` tables of a TOML file."""
        import tomllib

        from .errors import DC2Error

        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except tomllib.TOMLDecodeError as e:
            raise DC2Error(f"not a valid TOML file: {e}", path=path) from e
        try:
            base = globals()["preset"](data.pop("preset", preset))
            unknown = set(data) - {"model", "train", "preprocess"}
            if unknown:
                raise ValueError(f"unknown sections {sorted(unknown)} (expected [model], [train], [preprocess])")
            return base.override(**{k: data.get(k) for k in ("model", "train", "preprocess")})
        except (TypeError, ValueError) as e:
            raise DC2Error(f"bad configuration: {e}", path=path) from e


def preset(name: str) -> Config:
    """The named preset: "paper" or "small"."""
    if name == "paper":
        return Config(
            preset="paper",
            model=ModelConfig(method="dc2net", n_frames=7, size=224, blocks=(3, 4, 6, 3),
                              widths=(128, 256, 512, 1024), stem_width=64, cardinality=32),
            train=TrainConfig(),
            preprocess=PreprocessConfig(size=224))
    if name == "small":
        # 20 epochs of ~3 000-3 800 segments (40 sweeps of 100 frames) take ~12-23 min on this
        # 2-core CPU (18 ms CPU per training sample, docs/training.md); the lr schedule is
        # compressed accordingly (x0.9 every 2 epochs, 3x the paper's lr). No reversal
        # augmentation: the sign of out-of-plane motion cannot be read from speckle
        # decorrelation (it is symmetric), and clinical sweeps follow a protocol direction
        # that the model should be free to learn, as the paper's does (its Fig. 5 discussion).
        return Config(
            preset="small",
            model=ModelConfig(method="dc2net", n_frames=7, size=64, blocks=(1, 1, 1, 1),
                              widths=(64, 128, 256, 512), stem_width=32, cardinality=16),
            train=TrainConfig(lr=3e-4, lr_decay_every=2, epochs=20, batch_size=48, cases_per_batch=4,
                              reverse_aug=0.0, intensity_aug=True, checkpoint_every=20, val_stride=2),
            preprocess=PreprocessConfig(size=64))
    raise ValueError(f"unknown preset {name!r}; known: {PRESETS}")


PRESETS = ("paper", "small")
