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

:func:`frame_geometry` decides the pixel scale and the poses of frames from the scene: the
image's whole transform to world (a SlicerIGT scene: 1 x 1 mm frames from OpenIGTLink under a
static ``ImageToProbe`` calibration, which carries the pixel scale, under a recorded
``ProbeToReference``), split as dc2core's readers split it, with the module's *Pixel spacing*
and *Calibration* fields where the scene does not scale the pixels.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .results import LPS_TO_RAS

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
                from dc2core.io._common import to_gray  # BT.601 luma, as every dc2 reader makes colour grey

                a = to_gray(a)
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


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class FrameGeometry:
    """How dc2 is to take the frames of a scene input (:func:`frame_geometry`).

    Attributes:
        spacing: (sx, sy) mm per pixel.
        poses_lps: (T, 4, 4) rigid ``frame_to_world`` LPS mm, or None (untracked).
        image_affine: (4, 4) non-rigid residual of the pixel -> mm affine (a PLUS / fCal
            calibration's few per cent: the Sweep field of that name), or None (rigid).
        source: where the pixel scale comes from, in words.
        notes: what the user should know (logged by the module).
    """

    spacing: tuple[float, float]
    poses_lps: np.ndarray | None
    image_affine: np.ndarray | None
    source: str
    notes: tuple[str, ...] = ()


def _scaled(sp, ref, tolerance=None) -> bool:
    """True when the pixel scale ``sp`` differs from ``ref`` (dc2core's scale tolerance, 0.1 %)."""
    from dc2core.io._common import SCALE_TOLERANCE

    tol = SCALE_TOLERANCE if tolerance is None else tolerance
    return max(abs(sp[0] / ref[0] - 1), abs(sp[1] / ref[1] - 1)) > tol


def frame_geometry(ijk_to_ras, to_world=None, *, height: int, name: str = "the image", transforms=(),
                   use_tracking: bool = False, pixel_spacing=None, calibration=None) -> FrameGeometry:
    """The frames' pixel scale, poses and non-rigid residual from what the scene does with them.

    Each pixel (col, row, 0, 1) of frame t is shown by Slicer at ``to_world[t] @ ijk_to_ras[t]``
    (RAS); dc2 takes ``F4 @ to_world[t] @ M @ ijk_to_ras[t]`` (LPS) apart with dc2core's
    ``split_pixel_affine`` (as its readers take PLUS's ImageToReference apart) into a rigid pose,
    the pixel scale and a residual. ``M`` is the *Calibration* field's Image -> Probe (identity
    without one), put between the image and its parent as ``dc2 --calibration`` puts it for a saved
    ``.seq.nrrd`` (``dc2core.io.slicer_seq``). The rules are that reader's:

    - a pixel scale that the transforms (or the calibration) bring wins; a *Pixel spacing* must
      agree with it (1 %);
    - else *Pixel spacing* replaces the image geometry's own scale;
    - else the geometry's own scale is used, unless it is the 1 x 1 mm placeholder of images from
      PLUS / OpenIGTLink (or makes the imaging depth implausible): refused, saying what to set.

    Args:
        ijk_to_ras: (T, 4, 4) each frame node's own IJKToRAS (parent transforms excluded).
        to_world: (T, 4, 4) RAS transform from the image node's parent to world at frame t: every
            transform node up the chain, the recorded ones at that frame's item
            (:func:`SlicerDC2Lib.nodes.image_chain`); None when the image has no parent.
        height: frame rows (for the placeholder's imaging depth).
        name: the image, for messages.
        transforms: ``(name, recorded)`` of each transform of that chain, from the image's parent up
            (``recorded``: the browser plays it; :attr:`SlicerDC2Lib.nodes.ImageChain.transforms`).
        use_tracking: the module's *Use tracking*: poses only then, and only when a transform of the
            chain is recorded (else every frame has one pose: no tracking).
        pixel_spacing: the *Pixel spacing* field (sx, sy) mm, or None.
        calibration: the *Calibration* field (a path dc2core's ``as_calibration`` reads), or None.

    Raises:
        dc2core.errors.SweepError: a placeholder scale nothing replaces, a calibration the scene
            already has, disagreeing fields, a chain that is not rigid once the scale is out.
    """
    from dc2core.errors import SweepError
    from dc2core.io._common import check_spacing, split_pixel_affine
    from dc2core.io.calibration import as_calibration
    from dc2core.io.plus import SPACING_AGREEMENT, is_placeholder_spacing
    from dc2core.io.plus_chain import split_transform_name

    ijk = np.asarray(ijk_to_ras, dtype=float)
    world = np.tile(np.eye(4), (len(ijk), 1, 1)) if to_world is None else np.asarray(to_world, dtype=float)
    labels = [f"{name} (frame {k}, with its transforms to world)" for k in range(len(ijk))]
    geo = split_pixel_affine(LPS_TO_RAS @ ijk, [f"{name} frame {k}" for k in range(len(ijk))], path=None).spacing
    names = [n for n, _ in transforms]
    recorded = [n for n, r in transforms if r]
    chain = ", ".join(f"{n!r} ({'recorded' if r else 'static'})" for n, r in transforms) or "none"
    user = None if pixel_spacing is None else check_spacing(pixel_spacing)
    bare = split_pixel_affine(LPS_TO_RAS @ world @ ijk, labels, path=None)
    split, notes = bare, []
    if calibration is not None:
        cal = as_calibration(calibration)
        maps = [n for n in names if (split_transform_name(n) or ("",))[0].startswith("Image")]
        if maps or _scaled(bare.spacing, geo):
            why = f"{maps[0]!r}, which maps the image," if maps else "transforms that scale its pixels"
            raise SweepError(f"Calibration does not apply: {name} already sits under {why} in the scene "
                             f"(transforms above it: {chain}); clear Calibration, or take that transform out of "
                             "the image's parents")
        if _scaled(cal.spacing, (1.0, 1.0)) and _scaled(geo, (1.0, 1.0)):
            raise SweepError(f"Calibration scales the pixels by ({cal.spacing[0]:.6g}, {cal.spacing[1]:.6g}) mm "
                             f"and {name}'s own geometry already does ({geo[0]:.6g}, {geo[1]:.6g}) mm: a pixel-scaled "
                             "(PLUS / fCal) calibration goes with the 1 x 1 mm geometry of images from PLUS / "
                             "OpenIGTLink")
        split = split_pixel_affine(LPS_TO_RAS @ world @ cal.pixel_to_probe @ ijk, labels, path=None)
    if _scaled(split.spacing, geo):
        sp = split.spacing
        source = "the Calibration field" if calibration is not None else f"the transforms above {name} ({chain})"
        if user is not None and _scaled(user, sp, SPACING_AGREEMENT):
            raise SweepError(f"Pixel spacing {user[0]:g} x {user[1]:g} mm disagrees with the pixel scale "
                             f"{sp[0]:.6g} x {sp[1]:.6g} mm of {source}: clear Pixel spacing (0) or correct it")
    elif user is not None:
        sp, source = user, "the Pixel spacing field"
    elif is_placeholder_spacing(geo, height):
        raise SweepError(
            f"{name}'s frames are {geo[0]:g} x {geo[1]:g} mm per pixel (imaging depth {height * geo[1]:g} mm): the "
            "placeholder of images from PLUS / OpenIGTLink, and no transform above the image scales its pixels "
            f"(transforms above it: {chain}). Put the image node under its ImageToProbe calibration transform, or "
            "set Calibration (the probe's Image->Probe: a PLUS device set, .tfm/.h5 or a 4x4 text matrix), or "
            "Pixel spacing (mm)")
    else:
        sp, source = geo, f"{name}'s geometry"
    poses = split.poses if use_tracking and recorded else None
    if use_tracking and not recorded:
        notes.append(f"Use tracking: no transform above {name} is recorded in its browser (transforms above it: "
                     f"{chain}), so no tracking is passed to dc2")
    return FrameGeometry(spacing=tuple(float(v) for v in sp), poses_lps=poses, image_affine=split.image_affine,
                         source=source, notes=tuple(notes))


@dataclass(frozen=True)
class ExportedSweep:
    """The temporary dc2 input: ``path`` (frames) and, when masks were given, ``mask_path``;
    what dc2 must be told besides: ``pixel_spacing`` (an untracked sweep's, as ``--pixel-spacing``,
    so that dc2 takes it as given) or ``calibration`` (an untracked sweep's non-rigid pixel ->
    image-frame affine, a 4x4 text matrix for ``--calibration``, which the metafile cannot hold
    without per-frame transforms)."""

    path: Path
    mask_path: Path | None
    pixel_spacing: tuple[float, float] | None = None
    calibration: Path | None = None


def write_sweep_file(folder: str | Path, frames, spacing, *, poses_lps=None, masks=None,
                     name: str = "slicer_sweep", image_affine=None) -> ExportedSweep:
    """Write ``folder/NAME.igs.mha`` (and ``NAME_mask.igs.mha``) for ``dc2``.

    Args:
        frames: (T, H, W) uint8 or float32 (see :func:`frames_from_arrays`).
        spacing: (sx, sy) mm per pixel, columns then rows (:attr:`FrameGeometry.spacing`).
        poses_lps: optional (T, 4, 4) ``frame_to_world`` LPS mm (from
            :func:`frame_geometry`); ``None`` = an untracked sweep.
        masks: optional (T, H, W) labelmaps on the frames.
        image_affine: optional (4, 4) non-rigid residual (:attr:`FrameGeometry.image_affine`):
            folded into the per-frame ImageToReference of a tracked sweep, written as
            ``NAME_calibration.txt`` for an untracked one.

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
                  meta={"source": "3D Slicer"}, image_affine=image_affine)
    path = folder / f"{name}.igs.mha"
    write_plus_metafile(sweep, path, overwrite=True, write_masks=mask_stack is not None)
    mask_path = None
    if mask_stack is not None:
        from dc2core.io.plus_writer import mask_path as mask_path_for

        mask_path = mask_path_for(path)
    if sweep.poses is not None:
        return ExportedSweep(path=path, mask_path=mask_path)
    if sweep.image_affine is None:
        return ExportedSweep(path=path, mask_path=mask_path, pixel_spacing=sweep.spacing)
    calibration = folder / f"{name}_calibration.txt"  # pixels -> the image frame in mm, residual included
    matrix = sweep.image_affine @ np.diag([sweep.spacing[0], sweep.spacing[1], 1.0, 1.0])
    np.savetxt(calibration, matrix, fmt="%.17g", header="DC2 export: pixel (col, row, 0, 1) -> image frame mm")
    return ExportedSweep(path=path, mask_path=mask_path, calibration=calibration)
