"""A tiny *untrained* DC2-Net saved by the real checkpoint code, for tests of the plumbing (not accuracy)."""


def save_tiny_model(path, label_scale):
    """Write a 4-frame, 32-pixel small-preset network to ``path`` (seeded); returns ``path``."""
    import torch

    from dc2core.checkpoint import save_model
    from dc2core.config import preset
    from dc2core.models import build_model

    cfg = preset("small").override(model={"n_frames": 4, "size": 32, "widths": (8, 16, 32, 64), "stem_width": 8,
                                          "cardinality": 4}, preprocess={"size": 32})
    torch.manual_seed(0)
    save_model(path, build_model(cfg.model), cfg, label_scale=list(label_scale))
    return path
