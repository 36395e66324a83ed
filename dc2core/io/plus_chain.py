"""The transform chain that places a PLUS recording's frames, chosen as PLUS chooses it.

PLUS's VolumeReconstructor (``--image-to-reference-transform ImageToReference``) puts every
transform it knows into one transform repository: first the device set's
``CoordinateDefinitions`` (the calibration), then, per frame, the sequence file's
``Seq_FrameNNNN_<From>To<To>Transform`` fields with their statuses. It then asks for the path
from the image frame to the reference frame through that graph (each transform usable in both
directions) and multiplies along it. A transform that would close a loop is refused; the frame
is inserted only when every transform on the path has status OK (others are skipped, and the
output extent is computed from the inserted frames only).

Here the same: :func:`choose_chain` builds the graph (calibration transforms first, then the
file's transform names in sorted order, as PLUS's frame field map is sorted) and finds the
path; :func:`chain_ok` gives each frame's status; :func:`chain_poses` composes the chain and
splits the pixel scale and the non-rigid residual off the image-side transform. The device set
need not link Image to Probe by itself: ``TransducerToProbe`` in the device set and a per-frame
``ImageToTransducerTransform`` (what vtkPlusUsDevice writes when the device set names
``ImageToTransducerTransformName``) make the chain together.

A transform given by a device set *and* by the file: PLUS's repository
(vtkIGSIOTransformRepository::SetTransform) updates an existing transform of the same direction
with each frame's value and status, and refuses the inverse direction (it exists, computed);
DC2 does the same (the file's ``ImageToProbeTransform`` replaces the device set's ImageToProbe;
a file's ``ProbeToImageTransform`` is left out). A calibration that is a single matrix (a
``.tfm``, a text matrix, ``image_to_probe=``) has no PLUS counterpart: it wins over the file's.

Differences from PLUS, on purpose: a missing ``...TransformStatus`` counts as OK (PLUS refuses
the frame), so files written by other tools read too; a per-frame transform PLUS refuses (it
would close a loop, or it is the inverse of a device-set one) is left out with a note, where
PLUS's VolumeReconstructor skips every frame (SetTransforms fails).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SweepError
from ._common import PixelAffineSplit, check_matrices, parse_numbers, split_pixel_affine
from .calibration import Calibration, DeviceSet, frame_name, frame_path, unlinked

#: Names tried, in order, as the world frame when the caller names none.
DEFAULT_WORLDS = ("Reference", "Tracker")


def split_transform_name(name: str) -> tuple[str, str] | None:
    """``ProbeToTracker`` -> (``Probe``, ``Tracker``); None unless exactly one ``To`` is followed by
    an upper-case letter (PLUS's rule: the first ``To`` of ``ToolToTracker`` is not one)."""
    hits = [i for i in range(1, len(name) - 2) if name[i:i + 2] == "To" and name[i + 2].isupper()]
    if len(hits) != 1:
        return None
    i = hits[0]
    return frame_name(name[:i]), frame_name(name[i + 2:])


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class Edge:
    """One transform of the graph: ``src`` -> ``dst``; ``matrix`` for a constant (calibration) one,
    None for a per-frame field ``Seq_FrameNNNN_<name>Transform``."""

    name: str
    src: str
    dst: str
    matrix: np.ndarray | None = None


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class Chain:
    """The path from the image frame to the world frame: ``steps`` in order of application, each
    (edge, inverted); ``notes`` say what was left out and why."""

    image: str
    world: str
    steps: tuple
    notes: tuple

    @property
    def frame_names(self) -> list[str]:
        """The per-frame transforms the chain uses (their statuses decide which frames are kept)."""
        return [e.name for e, _ in self.steps if e.matrix is None]

    def describe(self) -> str:
        """``ImageToProbe[calibration] + ProbeToTracker + inv(ReferenceToTracker)``."""
        parts = []
        for e, inv in self.steps:
            s = e.name + ("[calibration]" if e.matrix is not None else "")
            parts.append(f"inv({s})" if inv else s)
        return " + ".join(parts)


def _path(edges: list[Edge], a: str, b: str):
    """Steps (edge, inverted) from frame a to frame b, or None (breadth first; the graph is a tree)."""
    steps = frame_path([(e.src, e.dst) for e in edges], a, b)
    return None if steps is None else [(edges[k], inv) for k, inv in steps]


def build_graph(file_names, calibration: Calibration | DeviceSet | None) -> tuple[list[Edge], list[str]]:
    """Edges in PLUS's order (calibration transforms, then the file's sorted names) and notes."""
    edges: list[Edge] = []
    notes: list[str] = []
    persistent = calibration is not None and calibration.persistent
    if calibration is not None:
        for src, dst, m in calibration.transforms:
            if src == dst or _path(edges, src, dst) is not None:
                notes.append(f"calibration's {src}To{dst} left out (it would close a loop)")
                continue
            edges.append(Edge(f"{src}To{dst}", src, dst, np.asarray(m, dtype=np.float64)))
    for name in sorted(file_names):
        ends = split_transform_name(name)
        if ends is None or ends[0] == ends[1]:
            notes.append(f"{name}Transform left out (not a <From>To<To> name)")
            continue
        src, dst = ends
        same = [k for k, e in enumerate(edges) if {e.src, e.dst} == {src, dst}]
        if same and edges[same[0]].matrix is not None:
            given = edges[same[0]]
            if persistent and (given.src, given.dst) == (src, dst):  # PLUS updates the device set's
                edges[same[0]] = Edge(name, src, dst)
                notes.append(f"the file's per-frame {name}Transform replaces the device set's {given.name}, as in "
                             "PLUS's transform repository")
            elif persistent:
                notes.append(f"the file's {name}Transform is left out: the device set gives its inverse {given.name} "
                             "(PLUS refuses it)")
            else:
                notes.append(f"the file's {name}Transform is ignored: the calibration gives {given.name}")
            continue
        if _path(edges, src, dst) is not None:
            notes.append(f"{name}Transform left out (it would close a loop, as PLUS refuses)")
            continue
        edges.append(Edge(name, src, dst))
    return edges, notes


def choose_chain(file_names, calibration: Calibration | DeviceSet | None, *, reference: str | None = None,
                 image: str = "Image", path=None) -> Chain | None:
    """The chain from ``image`` to ``reference`` (default: Reference, else Tracker).

    Returns None for an untracked file (no chain, and no transform that would need a calibration).

    Raises:
        SweepError: ``reference`` named but not reachable, or the file tracks the probe (or the
            image) but nothing links the image to a world frame (a calibration is missing, or a
            device set given without the per-frame transform that links it to the image). The
            message names the frames that could not be linked and, with a device set, its file.
    """
    image = frame_name(image)
    edges, notes = build_graph(file_names, calibration)
    worlds = (frame_name(reference),) if reference is not None else DEFAULT_WORLDS
    for world in worlds:
        steps = _path(edges, image, world)
        if steps:
            return Chain(image=image, world=world, steps=tuple(steps), notes=tuple(notes))
    names = ", ".join(f"{e.name}{'[calibration]' if e.matrix is not None else ''}" for e in edges) or "none"
    needs_cal = any({image, "Probe"} & {e.src, e.dst} for e in edges if e.matrix is None)
    if reference is None and not needs_cal and not isinstance(calibration, DeviceSet):
        return None
    why = unlinked([(e.src, e.dst) for e in edges], image, *worlds)
    has_image = any(image in (e.src, e.dst) for e in edges)
    if isinstance(calibration, DeviceSet):  # a device set that needs the file's per-frame link to the image
        what = (f"the device set {calibration.source} does not link {image} to Probe, and the file has no per-frame "
                f"transform that does (e.g. {image}ToTransducerTransform)" if not has_image
                else f"with the device set {calibration.source}")
        raise SweepError(f"no transform chain from {image} to {' or '.join(worlds)} ({why}): {what}; transforms "
                         f"available: {names}", path=path)
    probe = next((e.name for e in edges if e.matrix is None and "Probe" in (e.src, e.dst)), None)
    if probe is not None and not has_image:
        raise SweepError(f"the file has {probe} transforms but no {image}ToProbe calibration: pass --calibration FILE "
                         "(a PLUS device-set XML, a Slicer/ITK .tfm/.h5 or a 4x4 text matrix; calibration= in Python)",
                         path=path)
    raise SweepError(f"no transform chain from {image} to {' or '.join(worlds)} ({why}); transforms available: {names}"
                     + (" (pass --calibration FILE for the ImageToProbe)" if not has_image
                        else " (pass --calibration FILE: the device set that links them)" if calibration is None
                        else ""), path=path)


def status_ok(ff: dict[str, str], name: str) -> bool:
    """True when frame fields ``ff`` hold ``<name>Transform`` and its status is OK (missing = OK)."""
    if name + "Transform" not in ff:
        return False
    return ff.get(name + "TransformStatus", "OK").strip().upper() == "OK"


def chain_ok(chain: Chain, fields: list[dict[str, str]]) -> np.ndarray:
    """(T,) bool: every per-frame transform of the chain present with status OK."""
    ok = np.ones(len(fields), dtype=bool)
    for name in chain.frame_names:
        ok &= np.array([status_ok(f, name) for f in fields], dtype=bool)
    return ok


def _step_matrices(edge: Edge, inv: bool, fields, keep, path) -> tuple[np.ndarray, list[str]]:
    if edge.matrix is not None:
        m = np.broadcast_to(edge.matrix, (len(keep), 4, 4)).copy()
        labels = [f"calibration's {edge.name}"] * len(keep)
    else:
        labels = [f"Seq_Frame{k:04d}_{edge.name}Transform" for k in keep]
        m = np.stack([parse_numbers(fields[k][edge.name + "Transform"], 16, what=lab, path=path).reshape(4, 4)
                      for k, lab in zip(keep, labels)])
    if inv:
        check_matrices(m, labels, path=path, rigid=False)
        m = np.linalg.inv(m)
        labels = [f"inverse of {lab}" for lab in labels]
    return m, labels


def chain_poses(chain: Chain, fields, keep: np.ndarray, *, path) -> tuple[PixelAffineSplit, bool]:
    """Compose ``chain`` for the frames ``keep``: (split, image side from the calibration).

    The image-side part (the leading constant transforms, i.e. the calibration; or else the first
    per-frame transform with the constant ones that follow it, e.g. a per-frame ImageToTransducer
    and the device set's TransducerToProbe) maps pixels and carries the pixel scale and the
    non-rigid residual: it is split by :func:`~dc2core.io._common.split_pixel_affine`. Every later
    transform must be rigid. ``split.poses`` are then the rigid ``frame_to_world`` of the kept frames.
    """
    steps = list(chain.steps)
    n_const = 0
    while n_const < len(steps) and steps[n_const][0].matrix is not None:
        n_const += 1
    n_head = max(n_const, 1)
    while n_head < len(steps) and steps[n_head][0].matrix is not None:
        n_head += 1
    head = steps[:n_head]
    m, labels = _step_matrices(*head[0], fields, keep, path)
    for e, inv in head[1:]:
        m2, _ = _step_matrices(e, inv, fields, keep, path)
        m = m2 @ m
    if not n_const and len(head) > 1:
        rest = " + ".join(f"inv({e.name})" if inv else e.name for e, inv in head[1:])
        labels = [f"{lab} + calibration's {rest}" for lab in labels]
    if n_const:
        last, inv = head[-1]
        split = split_pixel_affine(m[:1], [f"calibration {chain.image}To{last.src if inv else last.dst}"], path=path)
        poses = np.broadcast_to(split.poses[0], (len(keep), 4, 4)).copy()
    else:
        split = split_pixel_affine(m, labels, path=path)
        poses = split.poses
    for e, inv in steps[len(head):]:
        m2, lab = _step_matrices(e, inv, fields, keep, path)
        check_matrices(m2, lab, path=path, rigid=True)
        poses = m2 @ poses
    check_matrices(poses, [f"pose of Seq_Frame{k:04d}" for k in keep], path=path, rigid=True)
    return PixelAffineSplit(poses=poses, spacing=split.spacing, image_affine=split.image_affine,
                            singular_values=split.singular_values, elevation_flipped=split.elevation_flipped), \
        bool(n_const)
