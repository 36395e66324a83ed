"""Small synthetic cases and a tiny config shared by the training tests."""
from dc2core.config import preset
from dc2core.training.data import prepare_case
from dc2core.training.synthetic import make_tracked_sweep, speckle_volume

_VOL = None


def tiny_config(**train):
    t = {"batch_size": 8, "cases_per_batch": 2, "epochs": 2, "checkpoint_every": 2, "lr": 1e-3, **train}
    return preset("small").override(
        model={"n_frames": 4, "size": 32, "widths": (16, 32, 64, 128), "stem_width": 8, "cardinality": 8}, train=t)


def sweeps(n=4, t=14, seed0=0):
    global _VOL
    if _VOL is None:
        _VOL = speckle_volume((64, 64, 64), seed=0)
    return [make_tracked_sweep(t, 40, 40, seed=seed0 + s, volume=_VOL) for s in range(n)]


def cases(cfg, n_train=3, n_val=1, t=14):
    sw = sweeps(n_train + n_val, t)
    return ([prepare_case(s, cfg, case=f"c{k}", patient=f"p{k}", split="train") for k, s in enumerate(sw[:n_train])],
            [prepare_case(s, cfg, case=f"v{k}", patient=f"q{k}", split="val") for k, s in enumerate(sw[n_train:])])
