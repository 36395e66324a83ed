"""Image -> Probe calibrations: PLUS device sets, Slicer / ITK transform files, plain matrices.

One entry point, :func:`read_calibration`, returns a :class:`Calibration`: the full affine that
maps image **pixels** (col, row, 0, 1) to probe mm, as PLUS's ``ImageToProbe`` does (the pixel
scale folded in, and, for an fCal calibration, not exactly a rotation once the scale is out).

Convention, per source:

- **PLUS device-set XML**: ``<CoordinateDefinitions><Transform From="Image" To="Probe"
  Matrix="16 numbers, row-major"/>``, used as written (PLUS applies it to pixel indices). The
  inverse direction (``From="Probe" To="Image"``) is inverted; without either, the product along
  the chain of ``CoordinateDefinitions`` that links Image to Probe (``ImageToTransducer`` +
  ``TransducerToProbe``), each usable both ways, as PLUS's transform repository finds it. All the
  transforms are kept (``Calibration.transforms``): PLUS puts them all in its transform
  repository, and so does the PLUS reader (e.g. ``reference="Phantom"``). A device set that does
  not link Image to Probe by itself (``TransducerToProbe`` only: the recording's per-frame
  ``ImageToTransducerTransform`` is the missing link) is a :class:`DeviceSet`, which the PLUS
  reader takes (:func:`read_device_set`) and :func:`read_calibration` refuses.
- **Slicer / ITK transform file** (``.tfm``, ``.txt`` starting ``#Insight Transform File``,
  ``.h5``, ``.hdf5``, ``.mat``; read with SimpleITK): ITK files hold the *resampling* (from
  parent) transform in **LPS**. Slicer saves a linear transform node whose matrix *to parent*
  (in its RAS scene) is ``M`` as ``T = inv(F M F)`` with ``F = diag(-1, -1, 1, 1)``; DC2 reads
  ``M = F inv(T) F``. PLUS's coordinates enter Slicer's scene unchanged (OpenIGTLink), so the
  ``ImageToProbe`` node's ``M`` *is* PLUS's matrix, pixels to probe mm.
- **Plain text matrix**: 16 numbers (4 rows of 4) or 12 (3 rows, ``0 0 0 1`` implied),
  separated by spaces, commas or semicolons; ``#`` lines and caption lines are skipped. The
  PLUS convention: pixels -> probe mm, modeling direction. 8 rows of 4 are a TUS-REC
  ``calib_matrix.csv``: rows 1-4 pixel -> image mm, rows 5-8 image mm -> tool, multiplied.
  TUS-REC's pixel coordinates start at 1 (the challenge's ``reference_image_points`` and
  landmarks): DC2's pixel (col, row), 0-based, is TUS-REC's (col + 1, row + 1), so the product
  is applied after that shift. The dict ``{"spacing", "image_to_tool"}`` (TUS-REC's image mm ->
  tool) is shifted alike, by one pixel (sx, sy) mm.

A rigid matrix in mm (image frame in mm -> probe) with the spacing known apart is
:meth:`Calibration.from_rigid`.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import FileFormatError, SweepError
from ._common import RIGID_ROUNDING, check_matrices, check_spacing, split_pixel_affine

__all__ = ["Calibration", "DeviceSet", "NonRigidity", "read_calibration", "read_device_set", "as_calibration"]

#: Largest calibration file read (a device set is a few kB; this bounds a hostile one).
MAX_CALIBRATION_BYTES = 16 << 20
ITK_SUFFIXES = (".tfm", ".h5", ".hdf5", ".mat")
LPS_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
#: TUS-REC pixel coordinates (1-based) of DC2's pixel indices (0-based): (col, row) -> (col + 1, row + 1).
TUSREC_PIXEL = np.array([[1.0, 0, 0, 1], [0, 1, 0, 1], [0, 0, 1, 0], [0, 0, 0, 1]])


def frame_name(name: str) -> str:
    """PLUS capitalises coordinate frame names: ``image`` -> ``Image``."""
    name = str(name).strip()
    return name[:1].upper() + name[1:]


def frame_path(links, a: str, b: str) -> list[tuple[int, bool]] | None:
    """Steps ``(index into links, inverted)`` from frame ``a`` to frame ``b`` through ``links``
    (``(from, to)`` pairs, each usable both ways, as in PLUS's transform repository), or None.
    Breadth first; the links are a tree (loops are refused when they are made)."""
    if a == b:
        return []
    adj: dict[str, list] = {}
    for k, (f, t) in enumerate(links):
        adj.setdefault(f, []).append((k, False, t))
        adj.setdefault(t, []).append((k, True, f))
    prev = {a: None}
    todo = deque([a])
    while todo:
        node = todo.popleft()
        for k, inv, nxt in adj.get(node, []):
            if nxt not in prev:
                prev[nxt] = (node, k, inv)
                todo.append(nxt)
    if b not in prev:
        return None
    steps = []
    node = b
    while prev[node] is not None:
        node, k, inv = prev[node]
        steps.append((k, inv))
    return steps[::-1]


def frame_groups(links) -> list[set[str]]:
    """The sets of frames that ``(from, to)`` pairs link together (connected components)."""
    groups: list[set[str]] = []
    for f, t in links:
        hit = [g for g in groups if f in g or t in g]
        merged = {f, t}.union(*hit)
        groups = [g for g in groups if g not in hit] + [merged]
    return groups


def unlinked(links, *frames: str) -> str:
    """Which frames ``(from, to)`` pairs link each of ``frames`` to, for an error message."""
    groups = frame_groups(links)
    parts: list[str] = []
    done: set[str] = set()
    for name in frames:
        if name in done:
            continue
        g = next((g for g in groups if name in g), {name})
        same = [f for f in dict.fromkeys(frames) if f in g]
        done.update(same)
        who, others = " and ".join(same), ", ".join(sorted(g - set(same)))
        if others:
            parts.append(f"{who} {'are' if len(same) > 1 else 'is'} linked to {others}")
        else:
            parts.append(f"{who} {'are linked only to each other' if len(same) > 1 else 'is in no transform'}")
    return "; ".join(parts)


class NonRigidity(NamedTuple):
    """How far a calibration is from rigid.

    Attributes:
        singular_values: (3,) of the scale-free 3x3, descending (1, 1, 1 = rigid).
        max_corner_displacement_mm: largest distance, over the frame's four corner pixels, between
            where the full affine and its rigid part put the pixel (probe mm); None without a shape.
    """

    singular_values: tuple[float, float, float]
    max_corner_displacement_mm: float | None


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class Calibration:
    """An image -> probe calibration (see the module docstring).

    Attributes:
        pixel_to_probe: (4, 4) full affine, image pixels (col, row, 0, 1) -> ``to_frame`` mm.
        from_frame, to_frame: PLUS coordinate frame names (``Image``, ``Probe``).
        source: where it was read from (a path, or a description).
        transforms: every ``(from, to, (4, 4))`` of the device set (including this one, or the
            chain it was composed from), for chains through other frames;
            ``(from_frame, to_frame, pixel_to_probe)`` alone otherwise.
        persistent: True when ``transforms`` are a PLUS device set's (PLUS's persistent
            transforms): a recording's per-frame transform of the same name then replaces one of
            them, as in PLUS's transform repository. False for a single matrix (a ``.tfm``, a text
            matrix, ``image_to_probe=``), which wins over the recording's.

    Derived (computed on construction):
        spacing: (sx, sy) mm per pixel, the norms of the first two columns.
        rigid: (4, 4) image frame in **mm** -> probe: ``[R | t]`` with ``R`` the rotation of the
            polar decomposition of the scale-free 3x3.
        image_affine: (4, 4) residual ``[P | 0]``: ``pixel_to_probe == rigid @ image_affine @
            diag(sx, sy, 1, 1)`` on every pixel (the Sweep field of that name).
        singular_values: (3,) of the scale-free 3x3.
        elevation_flipped: the third column was negated (the matrix was left-handed; pixels have
            z = 0, so none moves).
    """

    pixel_to_probe: np.ndarray
    from_frame: str = "Image"
    to_frame: str = "Probe"
    source: str | None = None
    transforms: tuple = ()
    persistent: bool = False
    spacing: tuple[float, float] = field(init=False)
    rigid: np.ndarray = field(init=False, repr=False)
    image_affine: np.ndarray = field(init=False, repr=False)
    singular_values: np.ndarray = field(init=False, repr=False)
    elevation_flipped: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        m = np.asarray(self.pixel_to_probe, dtype=np.float64)
        what = f"{self.from_frame}To{self.to_frame} calibration"
        if m.shape != (4, 4):
            raise SweepError(f"{what} must be a 4x4 matrix, got shape {m.shape}", path=self.source)
        split = split_pixel_affine(m[None], [what], path=self.source)
        object.__setattr__(self, "pixel_to_probe", m)
        object.__setattr__(self, "from_frame", frame_name(self.from_frame))
        object.__setattr__(self, "to_frame", frame_name(self.to_frame))
        object.__setattr__(self, "spacing", split.spacing)
        object.__setattr__(self, "rigid", split.poses[0])
        object.__setattr__(self, "image_affine", np.eye(4) if split.image_affine is None else split.image_affine)
        object.__setattr__(self, "singular_values", split.singular_values)
        object.__setattr__(self, "elevation_flipped", split.elevation_flipped)
        if not self.transforms:
            object.__setattr__(self, "transforms", ((self.from_frame, self.to_frame, m),))

    @classmethod
    def from_rigid(cls, image_to_probe, spacing, *, from_frame="Image", to_frame="Probe", source=None) -> "Calibration":
        """A calibration from a rigid (4, 4) image frame in **mm** -> probe and (sx, sy) mm."""
        m = np.asarray(image_to_probe, dtype=np.float64)
        if m.shape != (4, 4):
            raise SweepError(f"image_to_probe must be a 4x4 matrix, got shape {m.shape}", path=source)
        check_matrices(m[None], ["image_to_probe"], path=source, rigid=True)
        sx, sy = check_spacing(spacing, path=source)
        return cls(m @ np.diag([sx, sy, 1.0, 1.0]), from_frame=from_frame, to_frame=to_frame, source=source)

    @property
    def is_rigid(self) -> bool:
        """True when the scale-free part is a rotation within number rounding."""
        return bool(np.abs(self.image_affine - np.eye(4)).max() <= RIGID_ROUNDING)

    @property
    def sweep_image_affine(self) -> np.ndarray | None:
        """``image_affine`` for a :class:`~dc2core.sweep.Sweep`: None when rigid."""
        return None if self.is_rigid else self.image_affine

    def non_rigidity(self, shape=None) -> NonRigidity:
        """Singular values, and (with the frame ``shape`` (H, W)) the largest corner displacement."""
        disp = None
        if shape is not None:
            h, w = (int(v) for v in shape)
            px = np.array([[0, 0, 0, 1], [w - 1, 0, 0, 1], [0, h - 1, 0, 1], [w - 1, h - 1, 0, 1]], dtype=np.float64)
            scale = np.diag([self.spacing[0], self.spacing[1], 1.0, 1.0])
            full = px @ self.pixel_to_probe.T
            rigid = px @ (self.rigid @ scale).T
            disp = float(np.linalg.norm((full - rigid)[:, :3], axis=1).max())
        return NonRigidity(tuple(float(v) for v in self.singular_values), disp)

    def summary(self, shape=None) -> dict:
        """JSON-ready description (for ``sweep.meta`` and report.json)."""
        nr = self.non_rigidity(shape)
        out = {"source": self.source, "transform": f"{self.from_frame}To{self.to_frame}",
               "spacing_mm": list(self.spacing), "rigid": self.is_rigid,
               "singular_values": list(nr.singular_values)}
        if nr.max_corner_displacement_mm is not None:
            out["max_corner_displacement_mm"] = nr.max_corner_displacement_mm
        if self.elevation_flipped:
            out["elevation_flipped"] = True
        return out


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class DeviceSet:
    """A PLUS device set's ``CoordinateDefinitions``: the transforms PLUS's transform repository
    holds before any frame is added (its persistent ones).

    The PLUS reader puts them in one graph with a recording's per-frame transforms
    (:mod:`.plus_chain`), so a device set that does not link Image to Probe by itself (PLUS's
    "calibrated for any imaging depth" layout: ``TransducerToProbe`` here, a per-frame
    ``ImageToTransducerTransform`` in the recording) still places the frames.

    Attributes:
        transforms: ``(from, to, (4, 4))`` in file order, frame names capitalised.
        source: the file.
    """

    transforms: tuple
    source: str | None = None
    persistent = True  # class constant: see Calibration.persistent

    def tree(self) -> list[int]:
        """Indices of the transforms PLUS keeps, in order: one that would close a loop (a path
        already links its frames) is refused, as vtkIGSIOTransformRepository::SetTransform does."""
        kept: list[int] = []
        for k, (f, t, _) in enumerate(self.transforms):
            if f != t and frame_path([self.transforms[i][:2] for i in kept], f, t) is None:
                kept.append(k)
        return kept

    def links(self, src: str = "Image", dst: str = "Probe") -> bool:
        """True when the device set alone links ``src`` to ``dst``."""
        kept = [self.transforms[i][:2] for i in self.tree()]
        return frame_path(kept, frame_name(src), frame_name(dst)) is not None

    def calibration(self, src: str = "Image", dst: str = "Probe") -> Calibration:
        """The ``src`` -> ``dst`` calibration: the transform (or its inverse) when the device set
        holds it, else the product along the chain that links them.

        Raises:
            FileFormatError: two such transforms, or none and no chain (the message names the
                frames that could not be linked).
            SweepError: the result is not a calibration (a zero column, beyond 10 % from rigid).
        """
        src, dst = frame_name(src), frame_name(dst)
        found = ", ".join(f"{f}To{t}" for f, t, _ in self.transforms)
        hits = [(f, t, m) for f, t, m in self.transforms if {f, t} == {src, dst}]
        if len(hits) > 1:
            raise FileFormatError(f"{len(hits)} {src}To{dst} transform (or its inverse) in CoordinateDefinitions; "
                                  f"found {found}", path=self.source)
        if hits:
            f, _, m = hits[0]
            m = m if f == src else np.linalg.inv(m)
            return Calibration(m, from_frame=src, to_frame=dst, source=self.source, transforms=self.transforms,
                               persistent=True)
        kept = [self.transforms[i] for i in self.tree()]
        steps = frame_path([(f, t) for f, t, _ in kept], src, dst)
        if steps is None:
            why = unlinked([k[:2] for k in kept], src, dst)
            raise FileFormatError(f"no {src}To{dst} transform (or its inverse) in CoordinateDefinitions; found "
                                  f"{found}; no chain of them links {src} to {dst} ({why}). It can place a PLUS "
                                  f"recording whose frames carry the missing link (e.g. a per-frame "
                                  f"{src}ToTransducerTransform): pass it with the recording", path=self.source)
        m = np.eye(4)
        for k, inv in steps:
            step = kept[k][2]
            if inv:
                check_matrices(step[None], [f"<Transform From={kept[k][0]!r} To={kept[k][1]!r}> (inverted)"],
                               path=self.source, rigid=False)
                step = np.linalg.inv(step)
            m = step @ m
        return Calibration(m, from_frame=src, to_frame=dst, source=self.source, transforms=self.transforms,
                           persistent=True)

    def summary(self, shape=None) -> dict:
        """JSON-ready description (``meta["calibration"]``): the file and its transforms."""
        return {"source": self.source, "transforms": [f"{f}To{t}" for f, t, _ in self.transforms],
                "image_linked_by": "the recording's per-frame transforms"}


# ----------------------------------------------------------------------------------------------
# readers
# ----------------------------------------------------------------------------------------------

def _numbers(text: str, n: int, *, what: str, path) -> np.ndarray:
    parts = text.replace(",", " ").replace(";", " ").split()
    try:
        vals = np.array([float(v) for v in parts])
    except ValueError as e:
        raise FileFormatError(f"{what} is not numeric: {text.strip()[:80]!r}", path=path) from e
    if vals.size != n:
        raise FileFormatError(f"{what} has {vals.size} numbers, expected {n}", path=path)
    return vals


def _device_set_transforms(path: Path, text: str) -> DeviceSet:
    import xml.etree.ElementTree as ET

    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise FileFormatError(f"not a valid XML device set ({e})", path=path) from e
    transforms = []
    for k, el in enumerate(root.iter("Transform")):
        f, t, mat = el.get("From"), el.get("To"), el.get("Matrix")
        if f is None or t is None or mat is None:
            continue  # not a CoordinateDefinitions transform (other elements may be named Transform)
        m = _numbers(mat, 16, what=f"<Transform From={f!r} To={t!r}> Matrix", path=path).reshape(4, 4)
        check_matrices(m[None], [f"<Transform From={f!r} To={t!r}>"], path=path, rigid=False)
        transforms.append((frame_name(f), frame_name(t), m))
    if not transforms:
        raise FileFormatError("no <CoordinateDefinitions><Transform From=.. To=.. Matrix=..> element: not a PLUS "
                              "device set with a calibration", path=path)
    return DeviceSet(tuple(transforms), source=str(path))


def _device_set(path: Path, text: str, src: str, dst: str, device_set_ok: bool = False) -> Calibration | DeviceSet:
    ds = _device_set_transforms(path, text)
    return ds if device_set_ok and not ds.links(src, dst) else ds.calibration(src, dst)


def _itk_file(path: Path, src: str, dst: str) -> Calibration:
    import SimpleITK as sitk

    try:
        tx = sitk.ReadTransform(str(path))
    except RuntimeError as e:
        raise FileFormatError(f"SimpleITK cannot read it as a transform: {str(e).strip().splitlines()[-1]}",
                              path=path) from e
    if tx.GetDimension() != 3:
        raise FileFormatError(f"expected a 3-D transform, found {tx.GetDimension()}-D", path=path)
    if not tx.IsLinear():
        raise FileFormatError(f"the transform ({tx.GetName()}) is not linear; a calibration must be a matrix",
                              path=path)
    origin = np.array(tx.TransformPoint((0.0, 0.0, 0.0)))
    t_itk = np.eye(4)
    t_itk[:3, 3] = origin
    for i in range(3):
        e = [0.0, 0.0, 0.0]
        e[i] = 1.0
        t_itk[:3, i] = np.array(tx.TransformPoint(tuple(e))) - origin
    if abs(np.linalg.det(t_itk[:3, :3])) < 1e-12:
        raise FileFormatError("the transform's matrix is singular", path=path)
    m = LPS_RAS @ np.linalg.inv(t_itk) @ LPS_RAS  # Slicer: file = inv(F M F), M the matrix to parent (RAS)
    return Calibration(m, from_frame=src, to_frame=dst, source=str(path))


def _text_matrix(path: Path, text: str, src: str, dst: str) -> Calibration:
    rows = []
    for line in text.splitlines():
        if line.lstrip().startswith("#"):
            continue
        parts = line.replace(",", " ").replace(";", " ").split()
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            continue  # a caption line
        if vals:
            rows.append(vals)
    flat = [v for r in rows for v in r]
    if rows and all(len(r) == 4 for r in rows) and len(rows) in (3, 4):
        m = np.eye(4)
        m[: len(rows)] = np.array(rows)
    elif len(flat) == 16 and len(rows) == 1:
        m = np.array(flat).reshape(4, 4)
    elif len(rows) == 8 and all(len(r) == 4 for r in rows):  # TUS-REC calib_matrix.csv
        a = np.array(rows)
        m = a[4:] @ a[:4] @ TUSREC_PIXEL  # TUS-REC pixel coordinates are 1-based
    else:
        shapes = sorted({len(r) for r in rows})
        raise FileFormatError(f"expected a 4x4 matrix (4 numeric rows of 4 values, or 3 rows), a TUS-REC "
                              f"calib_matrix (8 numeric rows of 4 values), a PLUS device-set XML or an ITK "
                              f"transform file; found {len(rows)} numeric rows of {shapes} values", path=path)
    if np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise FileFormatError(f"the matrix's last row is {m[3].tolist()}, expected 0 0 0 1", path=path)
    return Calibration(m, from_frame=src, to_frame=dst, source=str(path))


def read_calibration(path, *, from_frame: str = "Image", to_frame: str = "Probe") -> Calibration:
    """Read an image -> probe calibration (see the module docstring for each source's convention).

    Args:
        path: a PLUS device-set ``.xml``, a Slicer / ITK transform file (``.tfm``, ``.h5``,
            ``.hdf5``, ``.mat``, or ``.txt`` starting ``#Insight Transform File``), or a plain text
            4x4 matrix (``.txt``, ``.csv``, anything else).
        from_frame, to_frame: the transform to take from a device set (PLUS names).

    Returns:
        :class:`Calibration` (pixels -> probe mm).

    Raises:
        FileFormatError: missing, unreadable or malformed file; no such transform in the device set,
            and no chain of its transforms from ``from_frame`` to ``to_frame``.
        SweepError: a matrix with a zero column, or too far from rigid (singular values of the
            scale-free part outside 1 +- 10 %).
    """
    return _read(Path(path), frame_name(from_frame), frame_name(to_frame))


def read_device_set(path) -> DeviceSet:
    """The ``CoordinateDefinitions`` of a PLUS device-set XML, whether or not they link Image to
    Probe (give it to :func:`~dc2core.io.read_sweep` as ``calibration=`` with a recording whose
    per-frame transforms complete the chain).

    Raises:
        FileFormatError: missing, unreadable or malformed file, not XML, or no transform.
    """
    p = Path(path)
    text = _text(p)
    if not text.lstrip().startswith("<"):
        raise FileFormatError("not a PLUS device-set XML (it does not start with '<')", path=p)
    return _device_set_transforms(p, text)


def _text(p: Path, raw: bytes | None = None) -> str:
    if raw is None:
        _check_file(p)
        raw = p.read_bytes()
    return raw.decode("utf-8", errors="replace").lstrip("\ufeff")


def _check_file(p: Path) -> None:
    if not p.is_file():
        raise FileFormatError("calibration file not found" if not p.exists() else "calibration is not a file",
                              path=p)
    size = p.stat().st_size
    if size == 0:
        raise FileFormatError("empty calibration file", path=p)
    if size > MAX_CALIBRATION_BYTES:
        raise FileFormatError(f"calibration file is {size >> 20} MiB; a calibration is a few kB", path=p)


def _read(p: Path, src: str, dst: str, device_set_ok: bool = False) -> Calibration | DeviceSet:
    _check_file(p)
    if p.suffix.lower() in ITK_SUFFIXES:
        return _itk_file(p, src, dst)
    raw = p.read_bytes()
    if raw.startswith(b"\x89HDF"):
        return _itk_file(p, src, dst)
    text = _text(p, raw)
    head = text.lstrip()
    if head.startswith("<"):
        return _device_set(p, text, src, dst, device_set_ok)
    if head.startswith("#Insight Transform File"):
        return _itk_file(p, src, dst)
    return _text_matrix(p, text, src, dst)


def as_calibration(value, *, path=None, from_frame: str = "Image", to_frame: str = "Probe",
                   device_set_ok: bool = False) -> Calibration | DeviceSet:
    """A :class:`Calibration` from one, a :class:`DeviceSet`, a file path (:func:`read_calibration`)
    or a dict ``{"spacing": (sx, sy), "image_to_tool": 4x4}`` (TUS-REC's image frame in mm -> tool:
    its origin is TUS-REC's pixel (0, 0), one pixel before DC2's first, so the result is
    ``image_to_tool @ translate(sx, sy, 0)`` on DC2's image frame).

    With ``device_set_ok`` (the PLUS reader), a device set that does not link ``from_frame`` to
    ``to_frame`` by itself is returned as a :class:`DeviceSet` instead of refused.
    """
    src, dst = frame_name(from_frame), frame_name(to_frame)
    if isinstance(value, Calibration):
        return value
    if isinstance(value, DeviceSet):
        return value if device_set_ok and not value.links(src, dst) else value.calibration(src, dst)
    if isinstance(value, dict):
        missing = {"spacing", "image_to_tool"} - set(value)
        if missing:
            raise SweepError(f"calibration dict lacks {sorted(missing)}; expected keys 'spacing', 'image_to_tool'",
                             path=path)
        sx, sy = check_spacing(value["spacing"], path=path)
        m = np.asarray(value["image_to_tool"], dtype=np.float64)
        if m.shape != (4, 4):
            raise SweepError(f"calibration dict's image_to_tool must be a 4x4 matrix, got shape {m.shape}", path=path)
        shift = np.eye(4)
        shift[:2, 3] = sx, sy  # TUS-REC's image mm of DC2's pixel (0, 0)
        return Calibration.from_rigid(m @ shift, (sx, sy), from_frame=from_frame, to_frame="Tool",
                                      source="calibration dict")
    if isinstance(value, (str, Path)):
        return _read(Path(value), src, dst, device_set_ok)
    raise SweepError(f"calibration must be a file path, a Calibration, a DeviceSet or a dict, got "
                     f"{type(value).__name__}", path=path)
