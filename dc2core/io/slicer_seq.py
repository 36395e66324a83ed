"""3D Slicer image sequences (``.seq.nrrd``) with an optional companion transform sequence.

Image data: a NRRD whose ``kinds`` mark one axis ``list`` (the frame axis), either
last (current Slicer: ``domain domain domain list``, sizes ``W H 1 T``) or first (older
files: ``list domain domain [domain]``). The two non-singleton spatial axes are, in NRRD
order, image x (columns) then y (rows). Without ``kinds`` the last axis is the frame axis.

Geometry: ``space directions`` and ``space origin`` give the pixel -> space transform,
turned into LPS (``F = diag(-1, -1, 1, 1)`` when the NRRD space is RAS). Poses come from a
transform sequence metafile (``transforms=``, else the sibling ``NAME_transforms.seq.mha``, else
the folder's only transform sequence when it has as many items: :func:`find_transforms`), as
Slicer's Sequences module writes it: header only (``DimSize = 0 0 N``), one
``Seq_FrameNNNN_<Name>Transform`` per frame holding the transform node's matrix *to parent*
in Slicer's RAS world, a ``...TransformStatus`` and a ``Timestamp``. The world frame of the
sweep is LPS, so that an ITK volume compounded from it overlays the Slicer scene::

    frame_to_world_i = F @ T_i @ M @ F @ pixel_to_lps @ diag(1/sx, 1/sy, 1, 1)

with ``M`` the fixed ImageToProbe calibration the image sits under (``calibration=``; identity
without one) and (sx, sy) the column norms of the product (so a pixel-scaled T_i or M also works);
a non-rigid residual of the product (a PLUS calibration) becomes the sweep's ``image_affine``
(:func:`~dc2core.io._common.split_pixel_affine`). A recorded ``ProbeToReference`` over an image
with the 1 x 1 mm placeholder geometry of PLUS / OpenIGTLink images needs that calibration and is
refused without it. A pixel scale that is the image geometry's own is flagged as a placeholder as
the PLUS readers flag theirs (:func:`~dc2core.io.plus.placeholder_note`), and ``spacing=``
replaces it. Without transforms, poses are None.
"""
from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, SweepError
from ..sweep import Sweep
from . import metafile
from ._common import SCALE_TOLERANCE, case_name, check_spacing, parse_numbers, split_pixel_affine, to_gray
from .calibration import as_calibration
from .dropout import dropout_meta
from .plus import TRACKING, check_agrees, frame_fields, is_placeholder_spacing, placeholder_note
from .plus_chain import split_transform_name, status_ok
from .timing import PAIRED_BY_TIME, pair_by_time, same_index_values, spans_overlap

LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0])
LPS_FROM_RAS_4 = np.diag([-1.0, -1.0, 1.0, 1.0])
_RAS = {"right-anterior-superior", "ras", "right_anterior_superior"}
_LPS = {"left-posterior-superior", "lps", "left_posterior_superior"}
#: Bytes per element of the NRRD ``type`` names (NRRD0004 spec).
_NRRD_ITEMSIZE = {
    **dict.fromkeys(["signed char", "int8", "int8_t", "uchar", "unsigned char", "uint8", "uint8_t"], 1),
    **dict.fromkeys(["short", "short int", "signed short", "signed short int", "int16", "int16_t", "ushort",
                     "unsigned short", "unsigned short int", "uint16", "uint16_t"], 2),
    **dict.fromkeys(["int", "signed int", "int32", "int32_t", "uint", "unsigned int", "uint32", "uint32_t",
                     "float"], 4),
    **dict.fromkeys(["longlong", "long long", "long long int", "signed long long", "signed long long int", "int64",
                     "int64_t", "ulonglong", "unsigned long long", "unsigned long long int", "uint64", "uint64_t",
                     "double"], 8),
}


def read_nrrd_array(p: Path):
    """(pynrrd header, data in NRRD axis order) of a NRRD, with the size checks of
    docs/file-formats.md done before any byte is read."""
    import nrrd

    try:
        with open(p, "rb") as fh:
            head = fh.read(4)
            if head != b"NRRD":
                raise FileFormatError("not a NRRD file (no NRRD magic)", path=p)
            fh.seek(0)
            header = nrrd.read_header(fh)
            sizes = [int(s) for s in header["sizes"]]
            itemsize = _NRRD_ITEMSIZE.get(str(header.get("type", "")).strip().lower())
            if itemsize is None:
                raise FileFormatError(f"unknown NRRD type {header.get('type')!r}", path=p)
            need = int(np.prod(sizes, dtype=object)) * itemsize
            enc = str(header.get("encoding", "raw")).lower()
            if "data file" in header or "datafile" in header:
                df = header.get("data file", header.get("datafile"))
                src = p.parent / str(df)
                if not src.is_file():
                    raise FileFormatError(f"detached data file {df!r} not found", path=p)
                avail = src.stat().st_size
            else:
                avail = p.stat().st_size - fh.tell()
            if 0 in sizes:
                raise FileFormatError(f"sizes {sizes} hold zero frames/pixels", path=p)
            if enc == "raw" and avail < need:
                raise FileFormatError(f"sizes {sizes} of {header['type']} need {need} bytes, the file holds {avail}"
                                      " (truncated?)", path=p)
            if enc in ("gzip", "gz", "bzip2", "bz2") and need > metafile.ZLIB_MAX_RATIO * avail + 1024:
                raise FileFormatError(f"sizes {sizes} need {need} bytes, more than {avail} compressed bytes can hold",
                                      path=p)
            data = nrrd.read_data(header, fh, str(p), index_order="F")
    except FileFormatError:
        raise
    except (nrrd.NRRDError, ValueError, KeyError, IndexError, OSError, EOFError, TypeError, zlib.error) as e:
        raise FileFormatError(f"cannot read NRRD: {e}", path=p) from e
    return header, np.asarray(data)


def _frame_axis(header, p: Path) -> int:
    dim = int(header["dimension"])
    kinds = [str(k).lower() for k in header.get("kinds", [])]
    if kinds:
        if len(kinds) != dim:
            raise FileFormatError(f"kinds {kinds} must have one entry per axis ({dim})", path=p)
        lists = [i for i, k in enumerate(kinds) if k == "list"]
        if not lists and dim == 3 and all(k in ("domain", "space") for k in kinds):
            return dim - 1  # a plain 3-D image (SimpleITK, Slicer's volume save): its slices are the frames
        if len(lists) != 1:
            raise FileFormatError(f"kinds {kinds} must mark exactly one axis 'list' (the frame axis)", path=p)
        return lists[0]
    return dim - 1


#: NRRD kinds of a per-pixel component (colour) axis.
VECTOR_KINDS = ("vector", "covariant-vector", "normal", "rgb-color", "rgba-color", "hsv-color", "xyz-color",
                "3-color", "4-color", "2-vector", "3-vector", "4-vector")


def _grey_without_vector_axis(header, data: np.ndarray, p: Path):
    """(header, data) with a colour (``vector``, ``RGB-color``...) axis made grey and removed.

    Slicer writes a vector volume sequence (RGB frames from a frame grabber or a webcam) as a 5-D NRRD
    whose component axis comes first: ``kinds: vector domain domain domain list``, ``sizes: 3 W H 1 T``,
    ``space directions: none (..) (..) (..) none`` (and ``axis 3 index values``: the list axis counted
    without the component axis). Colour becomes grey as in a metafile (BT.601 luma of the first three
    components); the returned header describes the remaining axes. Only a first component axis (where
    ITK and Slicer put it) is taken; other layouts are left to the checks of :func:`read_nrrd_frames`.
    """
    kinds = [str(k).lower() for k in header.get("kinds", [])]
    vec = [i for i, k in enumerate(kinds) if k in VECTOR_KINDS]
    if vec != [0] or len(kinds) != data.ndim:
        return header, data  # ITK and Slicer put the components first; any other layout is refused below
    v, c = vec[0], data.shape[vec[0]]
    if c not in (1, 3, 4):
        raise FileFormatError(f"the {kinds[v]} axis has {c} components; colour frames have 1, 3 or 4", path=p)
    moved = np.moveaxis(data, v, -1)
    grey = np.empty(moved.shape[:-1], dtype=np.uint8 if data.dtype == np.uint8 else np.float32)
    for i in range(moved.shape[0]):  # slice by slice: no float64 copy of the whole sequence
        sl = moved[i]
        grey[i] = to_gray(sl.reshape(-1, 1, c)).reshape(sl.shape[:-1])
    out = dict(header)
    out["kinds"] = [k for i, k in enumerate(header["kinds"]) if i != v]
    out["dimension"] = data.ndim - 1
    out["_vector_axis"] = v
    sd = header.get("space directions")
    if sd is not None:
        sd = np.asarray(sd, dtype=np.float64)
        if sd.ndim == 2 and sd.shape[0] == data.ndim:
            out["space directions"] = np.delete(sd, v, axis=0)
    return out, grey


def read_nrrd_frames(path: str | Path, *, plain_check: bool = True):
    """(frames (T, H, W), pixel_to_lps (4, 4) or None, timestamps (T,) or None) of a sequence NRRD.

    ``plain_check=False``: a plain 3-D image (no list axis) is not refused for a placeholder pixel
    spacing (an item of a Slicer ``.seq.mrb``, one frame whose geometry the caller checks; a stack
    whose spacing or calibration the caller gives)."""
    p = Path(path)
    header, data = read_nrrd_array(p)
    header, data = _grey_without_vector_axis(header, data, p)
    dim = data.ndim
    single = dim == 2  # one frame, no frame axis (a sweep still needs two: Sweep.require_frames)
    if single:
        data, dim, la = data[:, :, None], 3, 2
    elif dim in (3, 4):
        la = _frame_axis(header, p)
    else:
        raise FileFormatError(f"expected one 2-D frame or a 3- or 4-dimensional image sequence, got dimension {dim}",
                              path=p)
    spatial = [i for i in range(dim) if i != la]
    big = [i for i in spatial if data.shape[i] > 1]
    if len(big) != 2:
        raise FileFormatError(f"frames must be 2D: spatial sizes {[data.shape[i] for i in spatial]} (axis {la} is "
                              "the frame list)", path=p)
    ax_x, ax_y = big
    others = [i for i in spatial if i not in big]
    arr = np.transpose(data, [la, ax_y, ax_x] + others).reshape(data.shape[la], data.shape[ax_y], data.shape[ax_x])
    frames = np.ascontiguousarray(arr if arr.dtype == np.uint8 else arr.astype(np.float32))
    p2s = None
    sd = header.get("space directions")
    if sd is not None:
        sd = np.asarray(sd, dtype=np.float64)
        if single and sd.shape == (2, 3):
            sd = np.vstack([sd, np.full(3, np.nan)])
        if sd.shape != (dim, 3):
            raise FileFormatError(f"space directions must hold {dim} 3-vectors (or none), got shape {sd.shape}",
                                  path=p)
        dx, dy = sd[ax_x], sd[ax_y]
        if not (np.isfinite(dx).all() and np.isfinite(dy).all()) or min(np.linalg.norm(dx), np.linalg.norm(dy)) <= 0:
            raise FileFormatError(f"space directions of the image axes are not finite vectors: {dx}, {dy}", path=p)
        origin = np.asarray(header.get("space origin", np.zeros(3)), dtype=np.float64)
        if origin.shape != (3,) or not np.isfinite(origin).all():
            raise FileFormatError(f"space origin must be 3 finite numbers, got {origin.tolist()}", path=p)
        space = str(header.get("space", "left-posterior-superior")).lower()
        flip = LPS_FROM_RAS if space in _RAS else np.eye(3)
        if space not in _RAS | _LPS:
            raise FileFormatError(f"space {space!r} is not RAS or LPS", path=p)
        n = np.cross(dx, dy)
        p2s = np.eye(4)
        p2s[:3, 0], p2s[:3, 1], p2s[:3, 2] = flip @ dx, flip @ dy, flip @ (n / np.linalg.norm(n))
        p2s[:3, 3] = flip @ origin
    plain = plain_check and not single and "list" not in [str(k).lower() for k in header.get("kinds", [])]
    if plain:  # a plain 3-D image: its spacing must be real, not a writer's default
        sx, sy = (1.0, 1.0) if p2s is None else (float(np.linalg.norm(p2s[:3, 0])), float(np.linalg.norm(p2s[:3, 1])))
        if is_placeholder_spacing((sx, sy), frames.shape[1]):
            raise FileFormatError(f"a 3-D image without a frame ('list') axis, read as a stack of frames, whose pixel "
                                  f"spacing {sx:g} x {sy:g} mm looks like a placeholder (imaging depth "
                                  f"{frames.shape[1] * sy:g} mm); write it with its real spacing, or pass "
                                  "--pixel-spacing or --calibration", path=p)
    ts = None
    iv = header.get(f"axis {la} index values")
    if iv is None and "_vector_axis" in header:  # the list axis as numbered in the file, with the colour axis
        iv = header.get(f"axis {la + (header['_vector_axis'] <= la)} index values")
    if iv is not None:
        try:
            vals = np.array([float(v) for v in str(iv).split()])
            ts = vals if vals.shape == (frames.shape[0],) and np.isfinite(vals).all() else None
        except ValueError:
            ts = None
    return frames, p2s, ts


def companion_transforms(path: str | Path) -> Path:
    """The sibling transform sequence ``NAME_transforms.seq.mha`` of ``NAME.seq.nrrd``."""
    p = Path(path)
    return p.with_name(case_name(p) + "_transforms.seq.mha")


#: Suffixes of a transform sequence as Slicer saves one (``.seq.mha`` is its default).
TRANSFORM_SUFFIXES = (".seq.mha", ".seq.mhd")
#: Most candidate file names a message lists.
MAX_LISTED = 10


def transform_candidates(path: str | Path) -> list[Path]:
    """The ``*.seq.mha`` / ``*.seq.mhd`` files beside the image sequence ``path``, sorted: what
    ``--transforms`` may name. Left out: masks ``*_mask.*``, and ``X_transforms.seq.mha`` beside an
    ``X.seq.nrrd`` / ``X.seq.nhdr`` (the sibling of another image sequence, or of this one)."""
    p = Path(path)
    try:
        entries = list(p.parent.iterdir())
    except OSError:
        return []
    names = {f.name.lower() for f in entries}
    out = []
    for f in entries:
        low = f.name.lower()
        owner = low.rsplit("_transforms.", 1)[0] if "_transforms." in low else None
        if (not low.endswith(TRANSFORM_SUFFIXES) or "_mask." in low or not f.is_file()
                or owner is not None and {owner + ".seq.nrrd", owner + ".seq.nhdr"} & names):
            continue
        out.append(f)
    return sorted(out, key=lambda f: f.name)


def _items(path: Path):
    """(items, their index values or None) of a header-only transform sequence (``DimSize = 0 0 N``,
    as Slicer writes one), or None when ``path`` is not one (a PLUS recording with image data, no
    transforms, unreadable)."""
    try:
        h = metafile.read_header(path)
        if 0 not in h.dims:
            return None
        ff = frame_fields(h, None)
    except (FileFormatError, OSError):
        return None
    if not ff.transform_names():
        return None
    return len(ff.fields), _timestamps(ff.fields)


def _timestamps(fields) -> np.ndarray | None:
    """The ``Seq_FrameNNNN_Timestamp`` values of a sequence's frames, or None unless every frame has
    a finite one."""
    try:
        vals = np.array([float(f.get("Timestamp", "nan")) for f in fields])
    except ValueError:
        return None
    return vals if vals.size and np.isfinite(vals).all() else None


def find_transforms(path: str | Path, n_frames: int, image_ts=None) -> tuple[Path | None, str, bool]:
    """The transform sequence of the image sequence ``path`` when none is given, and a note.

    The sibling ``NAME_transforms.seq.mha`` if present; else the folder's *only* other transform
    sequence (:func:`transform_candidates`) when it is header-only and either has ``n_frames`` items
    or, with index values on both (``image_ts``, the images'), its time span covers at least half of
    the images' (:func:`~dc2core.io.timing.spans_overlap`; the two are then paired by time) and the
    folder holds no other image sequence (recordings all start near 0 s), as Slicer
    saves a recording under its own default names (``Image_Reference-Sequence.seq.nrrd`` +
    ``ImageToReference-Sequence.seq.mha``): the note says it was paired. Otherwise None and a note
    naming the sibling looked for and the candidates for ``transforms=``. Several candidates are
    never guessed between.

    Returns:
        (path or None, note, whether the note is a warning: a guess, or candidates left unused).
    """
    p = Path(path)
    sibling = companion_transforms(p)
    if sibling.is_file():
        return sibling, "", False
    cands = transform_candidates(p)
    got = _items(cands[0]) if len(cands) == 1 else None
    items, tts = got if got is not None else (None, None)
    if items == n_frames:
        return cands[0], (f"transform sequence {cands[0].name} paired with {p.name} by guess: there is no "
                          f"{sibling.name}, and it is the folder's only transform sequence, with {items} items as "
                          "the image sequence has; pass --transforms FILE (transforms= in Python) to choose"), True
    others = [f for f in p.parent.glob("*") if f != p and f.name.lower().endswith((".seq.nrrd", ".seq.nhdr"))
              and "_mask." not in f.name.lower()]
    if (items is not None and image_ts is not None and tts is not None and spans_overlap(image_ts, tts)
            and not others):  # with another image sequence beside it, whose recording it is cannot be told
        return cands[0], (f"transform sequence {cands[0].name} paired with {p.name} by guess: there is no "
                          f"{sibling.name}, and it is the folder's only transform sequence, recorded over the same "
                          f"time ({items} items, the image sequence {n_frames}); pass --transforms FILE "
                          "(transforms= in Python) to choose"), True
    note = f"no transform sequence {sibling.name} beside it"
    if len(cands) == 1:
        if items is None:
            why = "it is not a header-only transform sequence"
        elif image_ts is None or tts is None:
            why = (f"it has {items} items, the image sequence {n_frames}, and without index values on both "
                   "they cannot be paired by time")
        else:
            why = (f"it has {items} items, the image sequence {n_frames}, and its index values "
                   f"({tts.min():g}-{tts.max():g} s) do not cover the images' ({np.min(image_ts):g}-"
                   f"{np.max(image_ts):g} s)")
        note += (f"; the only candidate in its folder, {cands[0].name}, is not paired ({why}): pass the transform "
                 "sequence recorded with it as --transforms FILE (transforms= in Python)")
    elif cands:
        names = ", ".join(c.name for c in cands[:MAX_LISTED]) + (
            f" and {len(cands) - MAX_LISTED} more" if len(cands) > MAX_LISTED else "")
        note += (f"; candidates in its folder: {names}: pass the one recorded with it as --transforms FILE "
                 "(transforms= in Python)")
    return None, note, bool(cands)


def read_transform_sequence(path: str | Path, n_frames: int, image_ts=None):
    """Per-frame transforms of a (Slicer or PLUS) sequence metafile, header only.

    With as many items as the image sequence, item k goes with frame k (unless both have index
    values that differ: then as below). With another count, or other index values, each frame takes
    the transform at its index value, interpolated between the two nearest
    (:func:`~dc2core.io.timing.pair_by_time`), which needs the images' index values ``image_ts`` and
    a ``Timestamp`` on every transform.

    Returns (matrices (n_frames, 4, 4) as stored, NaN where not OK; ok (n_frames,) bool;
    transform name; labels; timestamps (n_frames,) s or None; the pairing's note or None: how they
    were paired by time, or that they were paired by item although their index values overlap).
    """
    p = Path(path)
    h = metafile.read_header(p)
    ff = frame_fields(h, None)
    counted = len(ff.fields)
    names = sorted(ff.transform_names())
    if not names:
        raise FileFormatError("no Seq_FrameNNNN_<Name>Transform fields", path=p)
    name = names[0] if len(names) == 1 else ("ImageToReference" if "ImageToReference" in names else None)
    if name is None:
        raise FileFormatError(f"several transforms {names}; expected one, or ImageToReference", path=p)
    ts = _timestamps(ff.fields)
    by_time = image_ts is not None and ts is not None and not same_index_values(ts, image_ts)
    item_note = None
    if counted == n_frames and by_time and not spans_overlap(image_ts, ts):
        by_time = False  # as many items on another clock: item k is frame k, as before
        if spans_overlap(image_ts, ts, fraction=0.0):  # ... or one clock, the transforms started late / early
            item_note = (f"paired item by item (item k with frame k, {counted} each), although its index values "
                         f"({ts.min():g}-{ts.max():g} s) differ from the images' ({np.min(image_ts):g}-"
                         f"{np.max(image_ts):g} s) and cover less than half of their time span: if both were "
                         "recorded on one clock, the poses are another time's")
    if counted != n_frames and not by_time:
        why = ("the image sequence has no index values" if image_ts is None
               else f"its Seq_FrameNNNN_Timestamp fields are missing or not numbers" if ts is None else "")
        raise SweepError(f"transform sequence has {counted} frames, the image sequence has {n_frames}"
                         + (f", and they cannot be paired by time: {why}" if why else ""), path=p)
    # frames without the transform (Slicer leaves a sequence's item out when it did not record) are
    # left out of the items, as Slicer's reader leaves them out of that transform's sequence
    have = [k for k, f in enumerate(ff.fields) if name + "Transform" in f]
    has = set(have)
    ok = np.array([k in has and status_ok(ff.fields[k], name) for k in range(counted)], bool)
    labels = [f"Seq_Frame{k:04d}_{name}Transform" for k in range(counted)]
    mats = np.full((counted, 4, 4), np.nan)
    for k in np.flatnonzero(ok):
        mats[k] = parse_numbers(ff.fields[k][name + "Transform"], 16, what=labels[k], path=p).reshape(4, 4)
        if not np.isfinite(mats[k]).all():  # before any interpolation: NumPy's SVD of inf does not return
            raise SweepError(f"{labels[k]} contains NaN or infinity", path=p)
    if not by_time:
        return mats, ok, name, labels, ts, item_note
    if not spans_overlap(image_ts, ts, fraction=0.0):
        raise SweepError(f"transform sequence's index values ({ts.min():g}-{ts.max():g} s) do not overlap the "
                         f"image sequence's ({np.min(image_ts):g}-{np.max(image_ts):g} s): no frame can be paired "
                         "with a transform", path=p)
    if len(have) < counted:
        ts, mats, ok = ts[have], mats[have], ok[have]
    pair = pair_by_time(image_ts, ts, mats, ok)
    frame_labels = [f"{name}Transform at {x:g} s" for x in np.asarray(image_ts, float)]
    return pair.matrices, pair.ok, name, frame_labels, np.asarray(image_ts, float), pair.summary(len(have))


def paired_by_time(notes) -> bool:
    """Whether a reader's notes say its transforms were paired with the images by time."""
    return any(PAIRED_BY_TIME in n for n in notes)


def _placed_frame(name: str) -> str | None:
    """The coordinate frame a transform name says it places: ``ProbeToReference-Sequence`` ->
    ``Probe``; None for a name that is not ``<From>To<To>`` (``LinearTransform-Sequence``, Slicer's
    ``Unknown1ToUnknown2``): an unnamed transform, taken as the image's parent."""
    base = name[: -len("-Sequence")] if name.endswith("-Sequence") else name  # Slicer's sequence node names
    ends = split_transform_name(base)
    return None if ends is None or base == "Unknown1ToUnknown2" else ends[0]


def _scaled(sp, geo_sp) -> bool:
    """True when a transform (or calibration) changed the image geometry's pixel scale ``geo_sp``."""
    return geo_sp is None or max(abs(sp[0] / geo_sp[0] - 1), abs(sp[1] / geo_sp[1] - 1)) > SCALE_TOLERANCE


def read_slicer_sweep(path: str | Path, *, transforms=None, spacing=None, calibration=None,
                      tracking: str = "require", invalid_tracking: str = "drop") -> Sweep:
    """Read a Slicer ``.seq.nrrd`` image sequence (+ transform sequence) into a :class:`Sweep`.

    Args:
        path: the image sequence.
        transforms: transform sequence metafile; default the sibling ``NAME_transforms.seq.mha``,
            else the folder's only transform sequence if it has as many items (:func:`find_transforms`).
        spacing: (sx, sy) mm: without space directions, or where the pixel scale is the image
            geometry's own (rigid transforms), it replaces the geometry's, as it replaces a PLUS
            file's ElementSpacing; with a pixel-scaled transform or a calibration it must agree (1 %).
        calibration: an Image->Probe calibration (:func:`~dc2core.io.calibration.as_calibration`): the
            fixed transform between the image volume and a recorded ``ProbeToReference`` in the Slicer
            scene, applied as the scene applies it (``T_i @ M @ IJKToRAS``). Refused with a transform
            named ``Image...`` (that one already maps the image).
        tracking: as for :func:`dc2core.io.plus.read_plus_sweep`: "require", "optional" (a transform
            sequence found beside the image that cannot be used is not: the sweep is read untracked,
            ``meta["tracking_unusable"]`` says why; one named by ``transforms=`` is refused) or "ignore".
        invalid_tracking: "drop" (default) or "keep": a frame whose transform status is not OK, as
            for :func:`dc2core.io.plus.read_plus_sweep` (:mod:`dc2core.io.dropout`).

    Returns:
        Sweep with ``meta["spacing_source"]`` and ``meta["spacing_placeholder"]`` set as the PLUS
        readers set them; ``meta["transforms_missing"]`` when no transform sequence was found (the
        sibling looked for, the candidates) and ``meta["read_warnings"]`` (report.json's warnings too)
        when one was paired by guess or candidates were left unused.

    Raises:
        SweepError: a transform named ``<Frame>To...`` for another frame than the image (e.g.
            ``ProbeToReference``) with the 1 x 1 mm placeholder geometry and no calibration (the
            image's calibration is missing), and the checks of :func:`read_transform_sequence`.
    """
    p = Path(path)
    if tracking not in TRACKING:
        raise ValueError(f"tracking must be one of {TRACKING}, got {tracking!r}")
    # a plain 3-D image's placeholder spacing is refused unless the caller gives the spacing (as for NIfTI)
    frames, p2s, ts = read_nrrd_frames(p, plain_check=spacing is None and calibration is None)
    t, height = frames.shape[0], frames.shape[1]
    user_sp = None if spacing is None else check_spacing(spacing, path=p)
    cal = None if calibration is None else as_calibration(calibration, path=p)
    tp = None if transforms is None else Path(transforms)
    if tp is not None and not tp.is_file():
        raise FileFormatError("transform sequence not found", path=tp)
    meta = {"source": str(p), "format": "slicer-seq-nrrd", "n_frames_in_file": t, "dropped_frames": []}
    notes, warnings = [], []
    if tp is None and tracking != "ignore":
        tp, found, warn = find_transforms(p, t, ts)
        notes += [found] if found else []
        warnings += [found] if warn else []
        if tp is None:
            meta["transforms_missing"] = found
    if p2s is not None:  # the image geometry's own pixel scale
        geo_sp, geo_src = (float(np.linalg.norm(p2s[:3, 0])), float(np.linalg.norm(p2s[:3, 1]))), "space directions"
    elif cal is not None:
        p2s, geo_sp, geo_src = np.eye(4), None, None  # pixel indices: the calibration scales them
    elif user_sp is not None:
        p2s, geo_sp, geo_src = np.diag([user_sp[0], user_sp[1], 1.0, 1.0]), user_sp, "spacing="
    else:
        raise SweepError("the NRRD has no space directions: pass spacing=(sx, sy) mm or calibration=", path=p)
    unit = (1.0, 1.0)
    if cal is not None and geo_sp is not None and _scaled(cal.spacing, unit) and _scaled(geo_sp, unit):
        raise SweepError(f"calibration= scales the pixels by ({cal.spacing[0]:.6g}, {cal.spacing[1]:.6g}) mm and the "
                         f"image geometry already does ({geo_sp[0]:.6g}, {geo_sp[1]:.6g}) mm: in the Slicer scene both "
                         "would apply. A pixel-scaled (PLUS / fCal) calibration goes with the 1 x 1 mm geometry of "
                         "images from PLUS / OpenIGTLink; with real pixel sizes in the image, pass the calibration "
                         "in mm", path=p)
    f4 = LPS_FROM_RAS_4
    mid = np.eye(4) if cal is None else cal.pixel_to_probe  # between the image volume and its recorded parent
    split = name = keep = unusable = None
    if tp is not None and tracking != "ignore":
        try:
            split, name, keep, ts_t = _tracked(p, tp, t, f4, mid, p2s, cal, geo_sp, height, notes, ts,
                                               warnings)
        except SweepError as e:
            if tracking == "require" or transforms is not None:  # a file the caller named is used, or refused
                raise
            unusable = str(e)
            notes.append("tracking unusable, read untracked: " + unusable.removeprefix(f"{p}: "))
        else:
            ts = ts if ts is not None else ts_t
            valid = np.zeros(t, bool)
            valid[keep] = True
            keep, drop_meta, drop_warnings = dropout_meta(
                t, np.ones(t, bool), valid, tracking_what=name, invalid_tracking=invalid_tracking,
                reason=None if not paired_by_time(notes) else f"they have no pose from {name} paired by time (outside its time span, in a gap, or next to an "
                "INVALID transform: see the pairing warning)")
            meta.update({"transforms": str(tp), "world": "LPS", **drop_meta,
                         "pose_source": name if cal is None else f"{cal.from_frame}To{cal.to_frame}[calibration] + "
                                                                 f"{name}"})
            notes += drop_warnings
            warnings += drop_warnings
    if split is not None:
        poses, sp, affine, scaled = split.poses, split.spacing, split.image_affine, _scaled(split.spacing, geo_sp)
        if "tracked_frames" in meta:  # frames with invalid tracking kept: the sweep is untracked
            poses = None
    elif cal is not None:  # untracked: the calibration (on the image geometry) gives the pixel scale only
        c = split_pixel_affine((f4 @ mid @ f4 @ p2s)[None], [f"{cal.from_frame}To{cal.to_frame} calibration"],
                               path=p)
        poses, sp, affine, scaled = None, c.spacing, c.image_affine, _scaled(c.spacing, geo_sp)
        notes.append("untracked: the calibration gives the pixel spacing only")
    else:
        poses, sp, affine, scaled = None, geo_sp, None, False
    if scaled:
        source = "calibration" if cal is not None else f"{name}Transform scale"
        if geo_src != "spacing=":
            check_agrees(user_sp, sp, "calibration" if cal is not None else f"{name}Transform", p)
    elif user_sp is not None:
        sp, source = user_sp, "spacing="  # replaces the image geometry's scale, as it replaces ElementSpacing
    else:
        sp, source = geo_sp, geo_src  # the geometry's own (the product's equals it within rounding)
    placeholder = placeholder_note(sp, source, height) if source == "space directions" else None
    if placeholder:
        notes.append(placeholder)
    meta.update({"spacing_source": source, "spacing_placeholder": bool(placeholder)})
    if unusable is not None:
        meta["tracking_unusable"] = unusable
    if cal is not None:
        meta["calibration"] = cal.summary(frames.shape[1:])
    if notes:
        meta["note"] = "; ".join(notes)
    if warnings:
        meta["read_warnings"] = warnings
    if keep is not None and keep.size < t:
        frames, ts = frames[keep], None if ts is None else ts[keep]
    return Sweep(frames=frames, spacing=sp, poses=poses, timestamps=ts, name=case_name(p), meta=meta,
                 image_affine=affine)


def _tracked(p, tp, t, f4, mid, p2s, cal, geo_sp, height, notes, image_ts=None, warnings=None):
    """(split of the kept frames' pixel -> LPS world, transform name, kept frame indices, the
    transform sequence's timestamps) of :func:`read_slicer_sweep`; SweepError when it cannot be used."""
    mats, ok, name, labels, ts_t, paired = read_transform_sequence(tp, t, image_ts)
    if paired:
        notes.append(f"{tp.name}: {paired}")
        if warnings is not None:
            warnings.append(f"{tp.name}: {paired}")
    keep = np.flatnonzero(ok)
    if keep.size == 0:
        raise SweepError(f"no frame has a pose ({paired})" if paired_by_time([paired or ""]) else
                         f"all transforms INVALID ({name}Transform): no usable frame", path=tp)
    placed = _placed_frame(name)
    image_named = placed is not None and placed.startswith("Image")
    if cal is not None and image_named:
        raise SweepError(f"calibration= does not apply: its transform sequence {tp.name} records {name}, which "
                         "already maps the image (a calibration goes with a recorded ProbeToReference)", path=p)
    split = split_pixel_affine(f4 @ mats[keep] @ mid @ f4 @ p2s, [labels[k] for k in keep], path=tp)
    if placed is not None and not image_named and cal is None and not _scaled(split.spacing, geo_sp):
        if is_placeholder_spacing(geo_sp, height):
            raise SweepError(
                f"its transform sequence {tp.name} records {name}, the pose of the {placed}, not of the image, and "
                f"the image's own geometry is {geo_sp[0]:g} x {geo_sp[1]:g} mm per pixel (the placeholder of an "
                f"image from PLUS / OpenIGTLink): in the Slicer scene the image sits under an ImageTo{placed} "
                "calibration that is not in these files: pass --calibration FILE (that transform as Slicer saves "
                "it, .h5 / .tfm / .txt, or a PLUS device set; calibration= in Python)", path=p)
        notes.append(f"{name} is taken as the image's parent transform: the image geometry (space directions, "
                     f"origin) places the pixels in the {placed} frame")
    return split, name, keep, ts_t
