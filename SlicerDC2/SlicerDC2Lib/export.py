"""Turn what Slicer holds (numpy arrays, IJKToRAS matrices) into a dc2 input file.

Slicer hands the module frames as numpy arrays (``slicer.util.arrayFromVolume``
gives ``(K, J, I)``: one frame node is ``(1, H, W)``, an RGB frame ``(1, H, W, 3)``)
and each frame's placement as its IJKToRAS matrix times its parent transform.
This module converts those to DC2's conventions and writes a temporary PLUS
metafile (``.igs.mha``) with ``dc2core.io.write_plus_metafile``; masks go to
``NAME_mask.igs.mha`` beside it, where ``dc2``'s reader finds them.

DC2's image frame: origin at the centre of pixel (0, 0), pixel (row i, col j) at
``(j * sx, i * sy, 0)`` mm, i.e. voxel index ``(I, J, K) = (j, i, 0)`` scaled by
the spacing; world coordinates are LPS mm (see ``results.py``).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .results import LPS_TO_RAS

#: ITU-R BT.601 luma weights, to turn an RGB(A) frame into grey.
_LUMA = np.array([0.299, 0.587, 0.114])


def frames_from_arrays(arrays) -> np.ndarray:
    """A list of per-frame arrays, or one ``(T, H, W)`` stack -> ``(T, H, W)`` uint8 or float32.

    Accepts what ``arrayFromVolume`` returns: ``(1, H, W)`` per frame node,
    ``(1, H, W, C)`` for RGB(A) (converted to grey with BT.601 luma), or a
    ``(T, H, W)`` volume whose slices are the frames.
    """
    if isinstance(arrays, np.ndarray) and arrays.ndim == 3:
        stack = arrays
    else:
        frames = []
        for n, a in enumerate(arrays):
            a = np.asarray(a)
            if a.ndim == 4 and a.shape[0] == 1:
                a = a[0]
            if a.ndim == 3 and a.shape[0] == 1:
                a = a[0]
            if a.ndim == 3 and a.shape[-1] in (3, 4):
                a = (a[..., :3].astype(np.float64) @ _LUMA).astype(a.dtype if a.dtype == np.uint8 else np.float32)
            if a.ndim != 2:
                raise ValueError(f"frame {n} has shape {a.shape}; expected (1, H, W), (1, H, W, 3) or (H, W)")
            frames.append(a)
        if not frames:
            raise ValueError("the sequence has no frames")
        shapes = {f.shape for f in frames}
        if len(shapes) != 1:
            raise ValueError(f"all frames must have one size, found {sorted(shapes)}")
        stack = np.stack(frames)
    if stack.dtype != np.uint8:
        stack = stack.astype(np.float32)
    return stack


def masks_from_arrays(arrays, shape: tuple[int, int, int]) -> np.ndarray:
    """Per-frame labelmaps -> ``(T, H, W)`` uint8 with 1 = prostate (any label > 0)."""
    masks = frames_from_arrays(arrays)
    if masks.shape != tuple(shape):
        raise ValueError(f"the mask sequence has shape {masks.shape}, the frames {tuple(shape)}: "
                         "they must have the same number and size of frames")
    return (masks > 0).astype(np.uint8)


def frame_to_world_lps(image_ijk_to_world_ras, spacing) -> np.ndarray:
    """(*, 4, 4) a frame node's IJK -> world RAS (parent transform @ IJKToRAS) -> ``frame_to_world`` LPS.

    Takes the pixel scale out (``spacing`` = (sx, sy) mm; K is scaled by 1) and
    flips RAS to LPS: ``F @ M @ diag(1/sx, 1/sy, 1, 1)``.
    """
    m = np.asarray(image_ijk_to_world_ras, dtype=float)
    sx, sy = (float(s) for s in spacing)
    unscale = np.diag([1.0 / sx, 1.0 / sy, 1.0, 1.0])
    return LPS_TO_RAS @ m @ unscale


@dataclass(frozen=True)
class ExportedSweep:
    """The temporary dc2 input: ``path`` (frames) and, when masks were given, ``mask_path``."""

    path: Path
    mask_path: Path | None


def write_sweep_file(folder: str | Path, frames, spacing, *, poses_lps=None, masks=None,
                     name: str = "slicer_sweep") -> ExportedSweep:
    """Write ``folder/NAME.igs.mha`` (and ``NAME_mask.igs.mha``) for ``dc2``.

    Args:
        frames: (T, H, W) uint8 or float32 (see :func:`frames_from_arrays`).
        spacing: (sx, sy) mm per pixel, columns then rows (a frame node's
            ``GetSpacing()[:2]``).
        poses_lps: optional (T, 4, 4) ``frame_to_world`` LPS mm (from
            :func:`frame_to_world_lps`); ``None`` = an untracked sweep.
        masks: optional (T, H, W) labelmaps on the frames.

    Raises:
        ImportError: dc2core is not installed in this Python.
        dc2core.errors.SweepError: frames, spacing, poses or masks are inconsistent.
    """
    try:
        from dc2core.io import write_plus_metafile
        from dc2core.sweep import Sweep
    except ImportError as e:
        raise ImportError("dc2core (with dc2core.io.write_plus_metafile) is needed to write the frames "
                          f"for dc2; install it in this Python (pip install dc2core): {e}") from e
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    frames = frames_from_arrays(frames)
    mask_stack = None if masks is None else masks_from_arrays(masks, frames.shape)
    sweep = Sweep(frames=frames, spacing=tuple(spacing), poses=poses_lps, masks=mask_stack, name=name,
                  meta={"source": "3D Slicer"})
    path = folder / f"{name}.igs.mha"
    write_plus_metafile(sweep, path, overwrite=True, write_masks=mask_stack is not None)
    mask_path = None
    if mask_stack is not None:
        from dc2core.io.plus_writer import mask_path as mask_path_for

        mask_path = mask_path_for(path)
    return ExportedSweep(path=path, mask_path=mask_path)
