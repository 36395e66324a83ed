"""A saved 3D Slicer scene: a MRML bundle (``.mrb``) or a ``.mrml`` file with its data files.

What a SlicerIGT user saves after recording a sweep (*File > Save*): the scene's MRML (XML) and
one file per storable node. The sweep is the scene's image sequence (a ``Sequence`` node whose
``DataNodeClassName`` is a volume, stored as ``.seq.nrrd``, or item by item as a ``.seq.mrb`` when
its items differ in geometry: then each item's own IJKToRAS is its pose, as an OpenIGTLink IMAGE
message from PLUS carries it), placed as the scene places it: its
sequence browser's proxy volume sits under a chain of transform nodes (``references="...
transform:ID"``), each either fixed (a calibration such as ImageToProbe: its storage file,
``.h5`` / ``.tfm`` / ``.txt``, else the MRML's ``matrixTransformToParent``) or the proxy of a
transform sequence the same browser plays back (ProbeToReference, recorded: its ``.seq.mha``, paired
with the images by index value as the browser pairs them: :mod:`dc2core.io.timing`). Frame i is then at::

    frame_to_world_i = F @ C_i @ F @ pixel_to_lps @ diag(1/sx, 1/sy, 1, 1),
    C_i = T_top(i) @ ... @ T_first(i)      (each node's matrix to parent, RAS)

in the scene's world, LPS (``F = diag(-1, -1, 1, 1)``), as for a ``.seq.nrrd``
(:mod:`dc2core.io.slicer_seq`, whose conventions and checks this shares). A bundle is unpacked
into a temporary folder, after its members are checked, and removed once read.
"""
from __future__ import annotations

import tempfile
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path, PurePosixPath
from urllib.parse import unquote

import numpy as np

from ..errors import DC2Error, FileFormatError, SweepError
from ..sweep import Sweep
from ._common import SCALE_TOLERANCE, case_name, check_spacing, split_pixel_affine
from .calibration import as_calibration, read_calibration
from .dropout import dropout_meta
from .plus import check_agrees, is_placeholder_spacing, placeholder_note
from .slicer_seq import LPS_FROM_RAS_4, _placed_frame, paired_by_time, read_nrrd_frames, read_transform_sequence

__all__ = ["SCENE_SUFFIXES", "read_slicer_scene", "scene_images", "MAX_BUNDLE_BYTES"]

SCENE_SUFFIXES = (".seq.mrb", ".mrb", ".mrml")
#: The most a bundle may unpack to (bytes): a long 640 x 480 recording is a few hundred MB.
MAX_BUNDLE_BYTES = 8 << 30
#: Most compression a bundle member may claim (a zip bomb claims more).
MAX_BUNDLE_RATIO = 1000
#: ``DataNodeClassName`` of the sequences that hold images.
VOLUME_CLASSES = ("vtkMRMLScalarVolumeNode", "vtkMRMLVectorVolumeNode")
#: MRML tags of transform nodes; only linear ones place a frame rigidly.
TRANSFORM_TAGS = ("LinearTransform", "Transform", "GridTransform", "BSplineTransform")


def _pairs(text: str | None) -> dict[str, str]:
    """MRML ``attributes="key:value;key2:value2"`` -> dict (a value may hold ':')."""
    out = {}
    for item in (text or "").split(";"):
        if ":" in item:
            k, v = item.split(":", 1)
            out[k.strip()] = v.strip()
    return out


def _refs(node: ET.Element) -> dict[str, list[str]]:
    """MRML ``references="role:id1 id2;role2:id3;"`` -> {role: [ids]}."""
    return {k: v.split() for k, v in _pairs(node.get("references")).items()}


class _Scene:
    """The parsed MRML: nodes by id, and the folder its file names are relative to."""

    def __init__(self, mrml: Path, root: Path, source: Path, inside: Path | None = None):
        self.source, self.root, self.inside = source, root, inside  # inside: a bundle's unpacked folder
        try:
            tree = ET.parse(mrml)
        except (ET.ParseError, OSError) as e:
            raise FileFormatError(f"cannot read the scene's MRML ({mrml.name}): {e}", path=source) from e
        top = tree.getroot()
        if top.tag != "MRML":
            raise FileFormatError(f"{mrml.name} is not a MRML scene (root element <{top.tag}>)", path=source)
        self.nodes = {n.get("id"): n for n in top if n.get("id")}

    def node(self, node_id: str, what: str) -> ET.Element:
        n = self.nodes.get(node_id)
        if n is None:
            raise FileFormatError(f"the scene refers to {what} {node_id}, which it does not hold", path=self.source)
        return n

    def file(self, node: ET.Element) -> Path:
        """The data file of a storable node (its storage node's ``fileName``), checked to exist."""
        ids = _refs(node).get("storage") or ([node.get("storageNodeRef")] if node.get("storageNodeRef") else [])
        if not ids:
            raise FileFormatError(f"node {node.get('name')!r} ({node.get('id')}) has no storage node: its data was "
                                  "not saved with the scene", path=self.source)
        store = self.node(ids[0], "storage node")
        name = store.get("fileName")
        if not name:
            raise FileFormatError(f"storage node {store.get('id')} of {node.get('name')!r} names no file",
                                  path=self.source)
        # Slicer URL-encodes the name it writes (a space as %20, a '%' as %25); a hand-written scene may not
        for cand in dict.fromkeys((unquote(name), name)):
            f = Path(cand) if Path(cand).is_absolute() else self.root / cand
            if self.inside is not None and not f.resolve().is_relative_to(self.inside.resolve()):
                raise FileFormatError(f"the data file {unquote(name)!r} of {node.get('name')!r} lies outside the "
                                      "bundle: a bundle holds its own data", path=self.source)
            if f.is_file():
                break
        else:
            raise FileFormatError(f"the data file {unquote(name)!r} of {node.get('name')!r} is not in the scene"
                                  f"{' bundle' if self.source.suffix.lower() == '.mrb' else ' folder'}",
                                  path=self.source)
        return f

    def rename(self, e: DC2Error, tmp: Path | None = None) -> DC2Error:
        """``e`` naming the scene (and the member, relative to it) instead of a file unpacked from a bundle
        (or a sequence bundle inside the scene) into a temporary folder that is gone once read."""
        if e.path is None:
            return e
        rel = None
        for base in ((self.root,) if self.inside is not None else ()) + ((tmp,) if tmp is not None else ()):
            try:
                rel = Path(e.path).relative_to(base)
                break
            except ValueError:
                continue
        if rel is None:
            return e
        msg = str(e).removeprefix(f"{e.path}: ")
        return type(e)(f"{rel.as_posix()} (in the bundle): {msg}", path=self.source)


def _unpack(path: Path, into: Path) -> Path:
    """Unpack a ``.mrb`` (zip) into ``into`` after checking every member; return its ``.mrml``."""
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise FileFormatError(f"not a MRML bundle (zip): {e}", path=path) from e
    with zf:
        infos = zf.infolist()
        total = 0
        for info in infos:
            pp = PurePosixPath(info.filename.replace("\\", "/"))
            if pp.is_absolute() or ".." in pp.parts or (pp.parts and ":" in pp.parts[0]):
                raise FileFormatError(f"bundle member {info.filename!r} points outside the bundle", path=path)
            total += info.file_size
            if info.file_size > MAX_BUNDLE_RATIO * max(info.compress_size, 1) + (1 << 20):
                raise FileFormatError(f"bundle member {info.filename!r} claims {info.file_size} bytes from "
                                      f"{info.compress_size}: not a bundle Slicer wrote", path=path)
        if total > MAX_BUNDLE_BYTES:
            raise FileFormatError(f"the bundle unpacks to {total / 2**30:.1f} GiB, more than "
                                  f"{MAX_BUNDLE_BYTES / 2**30:.0f} GiB", path=path)
        scenes = [i.filename for i in infos if i.filename.lower().endswith(".mrml") and not i.is_dir()]
        if not scenes:
            raise FileFormatError("the bundle holds no .mrml scene", path=path)
        # Slicer writes NAME/NAME.mrml (+ NAME/Data/...); the shallowest one is the scene
        scenes.sort(key=lambda n: (n.count("/"), n))
        try:
            zf.extractall(into)
        except (zipfile.BadZipFile, OSError, RuntimeError, EOFError) as e:
            raise FileFormatError(f"cannot unpack the bundle: {e}", path=path) from e
    return into / scenes[0]


def _image_sequences(scene: _Scene) -> list[ET.Element]:
    return [n for n in scene.nodes.values()
            if n.tag == "Sequence" and _pairs(n.get("attributes")).get("DataNodeClassName") in VOLUME_CLASSES]


def scene_images(path) -> list[str]:
    """The names of a saved scene's image sequences (what ``image=`` of :func:`read_slicer_scene` takes)."""
    p = Path(path)
    with tempfile.TemporaryDirectory(prefix="dc2-mrb-") as tmp:
        scene = _open(p, Path(tmp))
        return [n.get("name") for n in _image_sequences(scene)]


def _open(p: Path, tmp: Path) -> _Scene:
    if p.suffix.lower() == ".mrb":
        mrml = _unpack(p, tmp)
        return _Scene(mrml, mrml.parent, p, inside=tmp)
    return _Scene(p, p.parent, p)


def _index_values(seq: ET.Element) -> list[float] | None:
    """A sequence node's numeric index values, in item order, or None (text index, unparsable)."""
    if (seq.get("indexType") or "numeric") != "numeric":
        return None
    try:
        vals = [float(value) for _, value in _entries(seq)]
    except ValueError:
        return None
    return vals or None


def _linear_file(scene: _Scene, node: ET.Element) -> bool:
    """Whether a generic ``<Transform>`` node (what a registration such as Elastix writes, or a transform
    file loaded as is) holds a linear transform: its saved file, read with SimpleITK."""
    import SimpleITK as sitk

    if not _refs(node).get("storage"):
        return False
    f = scene.file(node)
    try:
        return bool(sitk.ReadTransform(str(f)).IsLinear())
    except RuntimeError as e:
        raise FileFormatError(f"SimpleITK cannot read it as a transform: {str(e).strip().splitlines()[-1]}",
                              path=f) from e


def _static_matrix(scene: _Scene, node: ET.Element) -> tuple[np.ndarray, str | None]:
    """A fixed linear transform node's matrix to parent (RAS): its saved file, as Slicer reads it,
    else the MRML's matrix attributes; and a warning, or None. A saved file that is missing is
    replaced by the MRML's matrix where the scene holds one, as Slicer does when it loads the
    scene (the matrix the node had when it was saved), with a warning."""
    ids = _refs(node).get("storage")
    missing = None
    if ids:
        try:
            return read_calibration(scene.file(node)).pixel_to_probe, None
        except FileFormatError as e:
            if "is not in the scene" not in str(e):
                raise
            missing = e
    for key, inverse in (("matrixTransformToParent", False), ("matrixTransformFromParent", True)):
        text = node.get(key)
        if text:
            try:
                m = np.array([float(v) for v in text.split()], dtype=np.float64).reshape(4, 4)
            except ValueError:
                raise FileFormatError(f"{key} of {node.get('name')!r} is not 16 numbers", path=scene.source) from None
            if not np.isfinite(m).all() or abs(np.linalg.det(m[:3, :3])) < 1e-12:
                raise FileFormatError(f"{key} of {node.get('name')!r} is not an invertible matrix", path=scene.source)
            note = None if missing is None else (
                f"{missing.args[0] if missing.args else missing}: the transform's matrix saved in the MRML is used "
                "instead, as Slicer does")
            return (np.linalg.inv(m) if inverse else m), note
    if missing is not None:
        raise missing
    raise FileFormatError(f"transform {node.get('name')!r} has neither a saved file nor a matrix", path=scene.source)


def _sensor_readings(scene: _Scene, p: Path, seq: ET.Element, name: str, t: int, ts, keep) -> dict:
    """An orientation sensor's readings (``meta["orientation_sensor"]``, as
    :func:`dc2core.io.plus.orientation_readings` gives them) for the frames ``keep`` of the image
    sequence ``seq``: the transform sequence of the same browser whose proxy node is ``name`` (with
    or without ``Transform``; or whose sequence is ``NAME-Sequence``), as SlicerIGT records a PLUS
    orientation sensor (``OrientationSensorToTracker``) streamed over OpenIGTLink; paired with the
    images as any recorded transform is (:func:`~dc2core.io.slicer_seq.read_transform_sequence`)."""
    from .plus import sensor_key, sensor_rotations

    key = sensor_key(name)
    found = None if seq.get("singletonTag") == "SequenceIndex" else _browser(scene, seq.get("id"))
    if found is None:
        raise SweepError(f"orientation sensor {name!r}: no sequence browser plays the image sequence, so the scene "
                         "recorded no transform with it", path=p)
    seqs = []
    for sid, pid in found[1].items():
        snode, pnode = scene.nodes.get(sid), scene.nodes.get(pid) if pid else None
        if snode is None or sid == seq.get("id"):
            continue
        shown = (pnode.get("name") if pnode is not None else None) or snode.get("name")
        seqs.append(shown)
        names = {snode.get("name"), None if pnode is None else pnode.get("name")}
        if names & {key, key + "Transform", f"{key}-Sequence", f"{key}Transform-Sequence"}:
            mats, ok, _, _, _, _ = read_transform_sequence(scene.file(snode), t, ts)
            keep = np.asarray(keep, dtype=np.int64)
            labels = [f"{snode.get('name')} at image frame {k}" for k in keep]
            return {"name": key + "Transform", "ok": ok[keep],
                    "rotations": sensor_rotations(mats[keep], ok[keep], labels, p)}
    raise SweepError(f"orientation sensor {name!r}: the sequence browser {found[0].get('name')!r} records no such "
                     f"transform (it records: {', '.join(str(n) for n in seqs) or 'nothing else'})", path=p)


def read_slicer_scene(path, *, image: str | None = None, spacing=None, calibration=None,
                      tracking: str = "require", invalid_tracking: str = "drop",
                      orientation_sensor: str | None = None) -> Sweep:
    """Read the image sequence of a saved Slicer scene (``.mrb`` or ``.mrml``) into a :class:`Sweep`.

    Args:
        path: the bundle, or the ``.mrml`` beside its data files.
        image: the image sequence node's name (or its proxy volume's) when the scene holds several
            (:func:`scene_images` lists them); one alone is taken.
        spacing: (sx, sy) mm: replaces a placeholder 1 mm image geometry (as for a ``.seq.nrrd``).
        calibration: the ImageToProbe the scene lacks (applied right above the image volume), for a
            scene whose image sits directly under the recorded ProbeToReference; refused when the
            scene's chain already holds a fixed transform.
        tracking, invalid_tracking: as for :func:`~dc2core.io.slicer_seq.read_slicer_sweep`.
        orientation_sensor: the recorded transform of an orientation sensor on the probe (an IMU,
            ``OrientationSensorToTracker``): its readings for the frames kept are in
            ``meta["orientation_sensor"]`` (:func:`_sensor_readings`).

    Raises:
        FileFormatError: not a scene, a hostile bundle, a file the scene names that is missing.
        SweepError: several image sequences and no ``image=``; a non-linear transform above the
            image; the checks of the ``.seq.nrrd`` reader.
    """
    p = Path(path)
    with tempfile.TemporaryDirectory(prefix="dc2-mrb-") as tmp:
        scene = _open(p, Path(tmp))
        try:
            return _read(scene, p, image=image, spacing=spacing, calibration=calibration, tracking=tracking,
                         invalid_tracking=invalid_tracking, tmp=Path(tmp), orientation_sensor=orientation_sensor)
        except DC2Error as e:
            renamed = scene.rename(e, Path(tmp))
            if renamed is e:
                raise
            raise renamed from e


def _choose(scene: _Scene, p: Path, image: str | None) -> ET.Element:
    seqs = _image_sequences(scene)
    if not seqs and image is None and _sequence_index(scene) is not None:
        return _sequence_index(scene)  # a sequence saved on its own as NAME.seq.mrb: its items are the frames
    if not seqs:
        video = [n.get("name") for n in scene.nodes.values() if n.tag == "Sequence" and _pairs(
            n.get("attributes")).get("DataNodeClassName") == "vtkMRMLStreamingVolumeNode"]
        if video:
            raise SweepError(f"the scene's image sequence {', '.join(map(repr, video))} holds compressed video "
                             "frames (vtkMRMLStreamingVolumeNode, an OpenIGTLink VIDEO stream), which dc2 does not "
                             "decode: record the images uncompressed (an IMAGE stream), or convert the sequence to "
                             "scalar volumes in Slicer before saving", path=p)
        raise SweepError("the scene holds no image sequence (a Sequence of volumes: record one with the "
                         "Sequences module)", path=p)
    names = [s.get("name") for s in seqs]
    if image is not None:
        hit = [s for s in seqs if s.get("name") == image or s.get("name") == f"{image}-Sequence"]
        if not hit:
            raise SweepError(f"the scene has no image sequence named {image!r}; it has: {', '.join(names)}", path=p)
        return hit[0]
    if len(seqs) > 1:
        raise SweepError(f"the scene holds {len(seqs)} image sequences ({', '.join(names)}): choose one with "
                         "--scene-image NAME (scene_image= in Python)", path=p)
    return seqs[0]


def _browser(scene: _Scene, seq_id: str):
    """(browser node, {sequence id: proxy id}) of the sequence browser that plays ``seq_id``, or None; a
    sequence the browser does not play back (``SynchronizationPropertiesMapN="playback false ..."``, N its
    postfix) is left out, its proxy a fixed transform as Slicer shows it."""
    for n in scene.nodes.values():
        if n.tag != "SequenceBrowser":
            continue
        refs = _refs(n)
        seq_of = {}
        # older scenes (the Sequences extension's early releases) name the role rootNodeRef, which Slicer renames
        # on reading (vtkMRMLSequenceBrowserNode::FixSequenceNodeReferenceRoleName)
        for base in ("rootNodeRef", "sequenceNodeRef"):
            seq_of.update({role[len(base):]: ids[0] for role, ids in refs.items() if role.startswith(base) and ids})
        if seq_id in seq_of.values():
            # a sequence whose "playback" is off leaves its proxy as saved when the browser moves: not recorded
            proxies = {sid: refs.get(f"dataNodeRef{post}", [None])[0] for post, sid in seq_of.items()
                       if sid == seq_id or "playback false" not in (n.get(f"SynchronizationPropertiesMap{post}") or "")}
            return n, proxies
    return None


def _sequence_index(scene: _Scene) -> ET.Element | None:
    """The index of a sequence bundle's own scene (``.seq.mrb``: one ``Sequence`` node, singleton tag
    ``SequenceIndex``, whose index values name the item volumes), or None."""
    idx = [n for n in scene.nodes.values() if n.tag == "Sequence" and n.get("singletonTag") == "SequenceIndex"]
    if len(idx) != 1:
        return None
    items = [scene.nodes.get(nid) for nid, _ in _entries(idx[0])]
    return idx[0] if items and all(n is not None and n.tag == "Volume" for n in items) else None


def _entries(seq: ET.Element) -> list[tuple[str, str]]:
    """(data node id, index value) of each item of a sequence node, in order."""
    out = []
    for item in (seq.get("indexValues") or "").split(";"):
        if ":" in item:
            nid, value = item.rsplit(":", 1)
            out.append((nid.strip(), value.strip()))
    return out


def _item_frames(scene: _Scene, index: ET.Element, p: Path):
    """(frames (T, H, W), pixel_to_lps (T, 4, 4), index values) of a sequence bundle's items, each its
    own volume file with its own geometry (Slicer saves a sequence so when its items differ in
    geometry: an OpenIGTLink image whose IMAGE message carries the pose, or a change of depth)."""
    frames, geos, values = [], [], []
    for k, (nid, value) in enumerate(_entries(index)):
        node = scene.node(nid, "sequence item")
        f = scene.file(node)
        fr, p2s, _ = read_nrrd_frames(f, plain_check=False)
        if fr.shape[0] != 1:
            raise FileFormatError(f"item {k} of the image sequence ({f.name}) holds {fr.shape[0]} frames, not one",
                                  path=p)
        if p2s is None:
            raise FileFormatError(f"item {k} of the image sequence ({f.name}) has no space directions", path=p)
        if frames and fr.shape[1:] != frames[0].shape:
            raise SweepError(f"the image sequence's frames change size during the recording ({frames[0].shape[1]} x "
                             f"{frames[0].shape[0]} pixels, then {fr.shape[2]} x {fr.shape[1]} at item {k}, index "
                             f"value {value}): one sweep has one frame size; crop the sequence in Slicer", path=p)
        frames.append(fr[0])
        geos.append(p2s)
        values.append(value)
    if not frames:
        raise FileFormatError("the image sequence holds no item", path=p)
    sp = np.array([[np.linalg.norm(g[:3, 0]), np.linalg.norm(g[:3, 1])] for g in geos])
    moved = np.flatnonzero(np.abs(sp / sp[0] - 1).max(axis=1) > SCALE_TOLERANCE)
    if moved.size:
        k = int(moved[0])
        raise SweepError(f"the image sequence's pixel spacing changes during the recording ({sp[0][0]:.4g} x "
                         f"{sp[0][1]:.4g} mm, then {sp[k][0]:.4g} x {sp[k][1]:.4g} mm at item {k}, index value "
                         f"{values[k]}: the depth was changed): one sweep has one pixel spacing; crop the sequence "
                         "in Slicer to one depth", path=p)
    try:
        ts = np.array([float(v) for v in values])
    except ValueError:
        ts = None
    return np.stack(frames), np.stack(geos), ts


def _image_frames(scene: _Scene, seq: ET.Element, p: Path, tmp: Path):
    """(frames, pixel_to_lps (T, 4, 4) or None, timestamps or None) of the image sequence ``seq``."""
    if seq.get("singletonTag") == "SequenceIndex":  # a sequence bundle read on its own
        return _item_frames(scene, seq, p)
    f = scene.file(seq)
    if f.name.lower().endswith(".mrb"):  # saved item by item (the items differ in geometry)
        sub = Path(tempfile.mkdtemp(prefix="sequence-", dir=tmp))
        mrml = _unpack(f, sub)
        inner = _Scene(mrml, mrml.parent, f, inside=sub)
        index = _sequence_index(inner)
        if index is None:
            raise FileFormatError(f"the image sequence's bundle {f.name} holds no sequence index", path=p)
        return _item_frames(inner, index, p)
    frames, p2s, ts = read_nrrd_frames(f)
    return frames, None if p2s is None else np.repeat(p2s[None], frames.shape[0], axis=0), ts


def _read(scene: _Scene, p: Path, *, image, spacing, calibration, tracking, invalid_tracking, tmp: Path,
          orientation_sensor: str | None = None) -> Sweep:
    from .slicer_seq import TRACKING

    if tracking not in TRACKING:
        raise ValueError(f"tracking must be one of {TRACKING}, got {tracking!r}")
    seq = _choose(scene, p, image)
    frames, p2s, ts = _image_frames(scene, seq, p, tmp)
    t, height = frames.shape[0], frames.shape[1]
    iv = _index_values(seq)
    if iv is not None and len(iv) == t:
        ts = np.asarray(iv, dtype=np.float64)
    user_sp = None if spacing is None else check_spacing(spacing, path=p)
    cal = None if calibration is None else as_calibration(calibration, path=p)
    meta = {"source": str(p), "format": "slicer-scene", "image_sequence": seq.get("name"),
            "n_frames_in_file": t, "dropped_frames": []}
    notes, warnings = [], []
    if p2s is None:
        if user_sp is None:
            raise SweepError(f"the image sequence {seq.get('name')!r} has no space directions: pass spacing=", path=p)
        p2s = np.repeat(np.diag([user_sp[0], user_sp[1], 1.0, 1.0])[None], t, axis=0)
    geo_sp = (float(np.linalg.norm(p2s[0, :3, 0])), float(np.linalg.norm(p2s[0, :3, 1])))
    # each item's own geometry differs: the pose is in the image's IJKToRAS (an OpenIGTLink IMAGE
    # message's matrix, as PLUS sends ImageToReference with EmbeddedTransformToFrame)
    embedded = tracking != "ignore" and not np.allclose(p2s, p2s[0], atol=1e-6)
    chain, unusable = [], None
    standalone = seq.get("singletonTag") == "SequenceIndex"
    found = None if standalone else _browser(scene, seq.get("id"))
    proxy_id = found[1].get(seq.get("id")) if found else None
    if tracking != "ignore":
        if standalone:
            unusable = None if embedded else ("the sequence was saved on its own, without the scene's transforms: "
                                              "nothing places its frames")
        elif proxy_id is None and found:
            unusable = (f"the sequence browser {found[0].get('name')!r} that plays the image sequence has no proxy "
                        "node for it (deleted before saving?), so nothing places it")
        elif proxy_id is None and not embedded:
            unusable = "no sequence browser in the scene plays the image sequence, so nothing places it"
        else:
            chain = _chain(scene, p, proxy_id, found[1], t, ts)
            if not embedded and not any(kind == "recorded" for kind, *_ in chain):
                unusable = ("the image is under no recorded transform" if not chain else
                            "every transform above the image is fixed: the scene recorded no tracking")
    if cal is not None and any(kind == "fixed" for kind, *_ in chain):
        fixed = ", ".join(name for kind, name, *_ in chain if kind == "fixed")
        raise SweepError(f"calibration= does not apply: the scene already holds the fixed transform(s) {fixed} "
                         "above the image", path=p)
    mid = np.eye(4) if cal is None else cal.pixel_to_probe
    f4 = LPS_FROM_RAS_4
    poses, sp, affine, source = None, geo_sp, None, "space directions"
    if unusable is not None and tracking == "require":
        raise SweepError(f"{unusable} ({seq.get('name')})", path=p)
    if unusable is not None:
        notes.append("untracked: " + unusable)
        meta["tracking_unusable"] = unusable
    if (chain or embedded) and unusable is None:
        prod = np.repeat(np.eye(4)[None], t, axis=0)
        ok = np.ones(t, bool)
        for kind, name, mats, good, note in chain:  # from the image up: C = T @ C
            prod = mats @ prod if kind == "recorded" else mats[None] @ prod
            if kind == "recorded":
                ok &= good
            if note:
                notes.append(note)
                warnings.append(note)
        keep = np.flatnonzero(ok)
        if keep.size == 0:
            raise SweepError("no frame of the image sequence has a valid pose", path=p)
        names = " <- ".join((["IJKToRAS per frame"] if embedded else []) + [name for _, name, *_ in chain])
        split = split_pixel_affine(f4 @ prod[keep] @ mid @ f4 @ p2s[keep],
                                   [f"frame {k} ({names})" for k in keep], path=p)
        recorded = ([f"{seq.get('name')} geometry"] if embedded else []) + [
            name for kind, name, *_ in chain if kind == "recorded"]
        first = chain[0] if chain else ("embedded", "")
        placed = _placed_frame(first[1]) if chain else None
        if (cal is None and not embedded and first[0] == "recorded" and placed is not None and not placed.startswith("Image")
                and is_placeholder_spacing(geo_sp, height) and max(
                    abs(split.spacing[0] / geo_sp[0] - 1), abs(split.spacing[1] / geo_sp[1] - 1)) <= SCALE_TOLERANCE):
            raise SweepError(
                f"the image sits directly under the recorded {first[1]}, the pose of the {placed}, with the "
                f"{geo_sp[0]:g} x {geo_sp[1]:g} mm placeholder geometry of an image from PLUS / OpenIGTLink: the "
                f"scene lacks the image's ImageTo{placed} calibration: pass --calibration FILE (calibration= in "
                "Python)", path=p)
        valid = np.zeros(t, bool)
        valid[keep] = True
        keep, drop_meta, drop_warnings = dropout_meta(
            t, np.ones(t, bool), valid, tracking_what=", ".join(recorded), invalid_tracking=invalid_tracking,
            reason=None if not paired_by_time(notes) else
            f"they have no pose from {', '.join(recorded)} paired by time (outside its time span, in a gap, or next "
            "to an INVALID transform: see the pairing warning)")
        meta.update({"world": "LPS", **drop_meta, "pose_source": names + (" + calibration" if cal is not None else "")})
        notes += drop_warnings
        warnings += drop_warnings
        scaled = max(abs(split.spacing[0] / geo_sp[0] - 1), abs(split.spacing[1] / geo_sp[1] - 1)) > SCALE_TOLERANCE
        sp, affine = split.spacing, split.image_affine
        poses = None if "tracked_frames" in meta else split.poses
        if scaled:
            source = "calibration" if cal is not None else "transform scale"
            check_agrees(user_sp, sp, "scene's transforms'", p)
    else:
        keep = np.arange(t)
        scaled = False
    if not scaled and user_sp is not None:
        sp, source = user_sp, "spacing="
    placeholder = placeholder_note(sp, source, height) if source == "space directions" else None
    if placeholder:
        notes.append(placeholder)
    meta.update({"spacing_source": source, "spacing_placeholder": bool(placeholder)})
    if orientation_sensor is not None:
        meta["orientation_sensor"] = _sensor_readings(scene, p, seq, orientation_sensor, t, ts, keep)
    if notes:
        meta["note"] = "; ".join(notes)
    if warnings:
        meta["read_warnings"] = warnings
    if keep.size < t:
        frames, ts = frames[keep], None if ts is None else ts[keep]
    return Sweep(frames=frames, spacing=sp, poses=poses, timestamps=ts, name=case_name(p), meta=meta,
                 image_affine=affine)


def _chain(scene: _Scene, p: Path, proxy_id: str, proxies: dict, t: int, ts) -> list:
    """The transforms above the image proxy, nearest first: ``(kind, name, matrices, ok, note)``
    with kind ``"fixed"`` ((4, 4), None) or ``"recorded"`` ((t, 4, 4) per frame, (t,) ok)."""
    recorded_by = {pid: sid for sid, pid in proxies.items() if pid}
    node = scene.node(proxy_id, "the image's proxy node")
    out, seen = [], set()
    while True:
        refs = _refs(node).get("transform")
        parent = refs[0] if refs else node.get("transformNodeRef")  # older scenes: transformNodeRef="ID"
        if parent is None:
            return out
        if parent in seen:
            raise FileFormatError(f"the scene's transforms form a loop at {parent}", path=p)
        seen.add(parent)
        node = scene.node(parent, "transform")
        name = node.get("name") or parent
        if node.tag not in TRANSFORM_TAGS:
            raise FileFormatError(f"the image's parent {name!r} is a <{node.tag}>, not a transform", path=p)
        if node.tag != "LinearTransform" and not (node.tag == "Transform" and _linear_file(scene, node)):
            raise SweepError(f"the transform {name!r} above the image is not linear (<{node.tag}>): a warped frame "
                             "cannot be compounded as a plane; harden or remove it in Slicer", path=p)
        if parent in recorded_by:
            tseq = scene.node(recorded_by[parent], "transform sequence")
            mats, ok, _, _, _, paired = read_transform_sequence(scene.file(tseq), t, ts)
            out.append(("recorded", name, mats, ok, f"{tseq.get('name')}: {paired}" if paired else None))
        else:
            m, note = _static_matrix(scene, node)
            out.append(("fixed", name, m, None, note))
