"""(A uniquely named module: test folders cannot share ``from conftest import``.)

Tiny synthetic masked sweeps for the segmentation tests: a bright ellipse on speckle noise."""
from __future__ import annotations

import numpy as np

from dc2core.sweep import Sweep


def disc_sweep(seed: int = 0, *, t: int = 12, h: int = 40, w: int = 48, field: bool = True, name: str = "s") -> Sweep:
    """A sweep whose 'prostate' is a bright ellipse that grows then shrinks along the sweep."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    cy, cx = h * rng.uniform(0.4, 0.6), w * rng.uniform(0.4, 0.6)
    radius = np.clip(np.sin(np.linspace(0.2, np.pi - 0.2, t)), 0, None) * min(h, w) * 0.3
    masks = np.stack([((yy - cy) / max(r, 1e-3)) ** 2 + ((xx - cx) / max(r * 1.2, 1e-3)) ** 2 <= 1
                      for r in radius]).astype(np.uint8)
    speckle = rng.rayleigh(1.0, size=(t, h, w))
    frames = np.clip(40 * speckle * (1 + 1.5 * masks), 0, 255).astype(np.uint8)
    fld = None
    if field:
        fld = np.ones((h, w), dtype=bool)
        fld[:, :2] = False
        fld[:, -2:] = False
        frames[:, ~fld] = 0
        masks[:, ~fld] = 0
    return Sweep(frames=frames, spacing=(0.3, 0.25), masks=masks, field=fld, name=name)




def masked_dataset(root, splits=("train", "train", "val", "test"), *, t: int = 6):
    """A dataset folder as ``dc2 simulate-dataset`` writes one: a ``.igs.mha`` sweep and its mask
    file per case (no field: PLUS files carry none), listed in ``root/manifest.csv``."""
    from dc2core.io import write_plus_metafile

    root.mkdir()
    lines = ["case,patient,split,path,mask_path"]
    for k, split in enumerate(splits):
        sweep = disc_sweep(k, t=t, name=f"c{k}")
        write_plus_metafile(sweep.with_(field=None), root / f"c{k}.igs.mha", write_masks=True)
        lines.append(f"c{k},p{k},{split},c{k}.igs.mha,c{k}_mask.igs.mha")
    (root / "manifest.csv").write_text("\n".join(lines) + "\n")
    return root
