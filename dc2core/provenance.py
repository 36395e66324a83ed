"""What a model file records about the sweeps it was made from, and which evaluated cases it saw.

Every model DC2 writes records its sweeps in its provenance (the ``.safetensors`` metadata's
``"provenance"``, a ``.json`` estimator's ``"provenance"`` key):

- ``dc2 train`` (and ``dc2 train-speckle``): ``"data"`` (the dataset folder(s), resolved) and
  ``"cases"``: one ``{"case", "patient", "split", "path", "data"}`` per sweep read, ``split``
  ``val`` validating, the others training. Models written before 2026-12-25 hold only the case names
  (``train_cases`` / ``val_cases``, DC2-Net) or only counts (``train_sweeps``, speckle-net: then
  every row of its folders but ``val`` trained, the rule of ``dc2 train-speckle`` until then).
- ``dc2 calibrate`` (and the hybrid that ``dc2 evaluate --method hybrid`` fits): ``"sweeps"``:
  ``{"path", "name", "frames"}`` per sweep (a hybrid's ``provenance`` itself;
  ``provenance["calibration"]`` of a speckle-net or a fine-tuned network). The other estimators of
  ``dc2 evaluate --method`` record their training split as ``"cases"``.
- A model made from another (``dc2 train --init``, ``dc2 calibrate --base``) records that file as
  ``{"path", "sha256", "provenance"}`` (:func:`model_file_record`) under ``"init"`` (a network)
  or the calibration's ``"base"``, so what the base saw is checked too.

:func:`model_sources` reads the provenance of a model file and of the files it is built from (a
registered estimator's base, a blend's members), :func:`recorded_sweeps` lists the sweeps a
provenance names, and :func:`training_overlap` says which evaluated manifest rows are among them
(``dc2 evaluate`` refuses to score those without ``--allow-training-data``).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

__all__ = ["file_sha256", "model_file_record", "file_provenance", "model_sources", "recorded_sweeps",
           "training_overlap", "manifest_records", "file_fingerprint"]

#: Bytes read from each end of a sweep file for its fingerprint (:func:`file_fingerprint`).
FINGERPRINT_BYTES = 1 << 20


def file_sha256(path) -> str:
    """The hex SHA-256 of a file's bytes (the one implementation: :mod:`dc2core.segmentation.model`'s)."""
    from .segmentation.model import file_sha256 as _sha

    return _sha(path)


def file_provenance(path) -> dict:
    """The provenance a model file records: a ``.safetensors`` network's metadata ``provenance``,
    a ``.json`` estimator's ``"provenance"`` key ({} when it has none)."""
    p = Path(path)
    if p.suffix.lower() == ".safetensors":
        from .checkpoint import read_model_meta

        return dict(read_model_meta(p).get("provenance") or {})
    d = json.loads(p.read_text())
    prov = d.get("provenance") if isinstance(d, dict) else None
    return dict(prov) if isinstance(prov, dict) else {}


def model_file_record(path, *, provenance: dict | None = None) -> dict:
    """``{"path", "sha256", "provenance"}`` of a model file another is made from (``init`` of a
    fine-tuned network, ``base`` of a calibration): its resolved path, the SHA-256 of its bytes and
    its own provenance (read from the file unless given)."""
    p = Path(path)
    return {"path": str(p.resolve()), "sha256": file_sha256(p),
            "provenance": file_provenance(p) if provenance is None else provenance}


def file_fingerprint(path) -> str | None:
    """``"SIZE:SHA256"`` of a sweep file, the hash over its first and last MiB: the same for a copy of
    the file under any name or folder (a dataset copied to scratch storage), cheap for a large one.
    None for a folder (a saved scene, a DICOM series) or a file that cannot be read."""
    import hashlib

    p = Path(path)
    try:
        if not p.is_file():
            return None
        size = p.stat().st_size
        h = hashlib.sha256()
        with open(p, "rb") as fh:
            h.update(fh.read(FINGERPRINT_BYTES))
            if size > FINGERPRINT_BYTES:
                fh.seek(max(FINGERPRINT_BYTES, size - FINGERPRINT_BYTES))
                h.update(fh.read(FINGERPRINT_BYTES))
    except OSError:
        return None
    return f"{size}:{h.hexdigest()}"


def manifest_records(rows, data_dir) -> list[dict]:
    """What a model trained or fitted on manifest ``rows`` records of them (``"cases"``): each with its
    file's :func:`file_fingerprint`, so that a copy of it is still known."""
    data = str(Path(data_dir).resolve())
    return [{"case": r["case"], "patient": r.get("patient", ""), "split": r["split"], "path": str(r["path"]),
             "data": data, "fingerprint": file_fingerprint(r["path"]),
             # the files its labels also depend on (a TUS-REC scan's calibration, a Slicer transform sequence)
             **{k: str(r[k]) for k in ("calibration_path", "transforms_path") if r.get(k)}} for r in rows]


def model_sources(path) -> list[tuple[str, dict]]:
    """(file, provenance) of a model file and of every file it is built from: a registered
    estimator's base, a blend's members. A file that cannot be read gives an empty provenance."""
    p = Path(path)
    try:
        if p.suffix.lower() != ".json":
            return [(str(p), file_provenance(p))]
        d = json.loads(p.read_text())
    except (OSError, ValueError):  # DC2Error is a ValueError; the estimator loader names what is wrong
        return [(str(p), {})]
    if not isinstance(d, dict):
        return [(str(p), {})]

    def inner(src):
        q = Path(src)
        return q if q.is_absolute() else p.parent / q

    if d.get("kind") == "registered" and isinstance(d.get("base"), str):
        return model_sources(inner(d["base"]))
    if d.get("kind") == "blend" and isinstance(d.get("members"), list):
        out = []
        for m in d["members"]:
            if isinstance(m, dict) and isinstance(m.get("path"), str):
                out += model_sources(inner(m["path"]))
        return out
    prov = d.get("provenance")
    return [(str(p), dict(prov) if isinstance(prov, dict) else {})]


def _folders(data) -> list[str]:
    if isinstance(data, str):
        return [data]
    if isinstance(data, list):
        return [d for d in data if isinstance(d, str)]
    return []


def recorded_sweeps(prov: dict, where: str = "the model") -> list[dict]:
    """Every sweep ``prov`` (a model's provenance) names, its own and those of the models it was
    made from: dicts with ``case`` and/or ``path``, ``data`` (the dataset folder the case name
    belongs to), ``role`` (train, val, calibration) and ``where`` (which model saw it). A legacy
    speckle-net (counts only) gives one entry per folder with ``all_but_val``: every row of that
    folder but split ``val`` trained it."""
    if not isinstance(prov, dict):
        return []
    out = []
    folders = _folders(prov.get("data"))
    cases = prov.get("cases")
    if isinstance(cases, list):
        for c in cases:
            if isinstance(c, dict):
                role = "val" if c.get("split") == "val" else "train"
                out.append({"case": c.get("case"), "path": c.get("path"), "data": c.get("data") or
                            (folders[0] if len(folders) == 1 else None), "role": role, "where": where,
                            "fingerprint": c.get("fingerprint")})
    else:
        for key, role in (("train_cases", "train"), ("val_cases", "val")):  # DC2-Net before 2026-12-25: names only
            names = prov.get(key)
            if isinstance(names, list) and len(folders) == 1:
                out += [{"case": n, "path": None, "data": folders[0], "role": role, "where": where}
                        for n in names if isinstance(n, str)]
        if prov.get("trained_by") == "dc2 train-speckle":  # before 2026-12-25: every row but val, of each folder
            out += [{"case": None, "path": None, "data": f, "role": "train", "all_but_val": True, "where": where}
                    for f in folders]
    sweeps = prov.get("sweeps")
    if isinstance(sweeps, list):
        out += [{"case": s.get("name"), "path": s.get("path"), "data": None, "role": "calibration", "where": where}
                for s in sweeps if isinstance(s, dict)]
    cal = prov.get("calibration")
    if isinstance(cal, dict):
        out += recorded_sweeps(cal, where)
    for key, what in (("init", "its --init model"), ("base", "its base model")):
        rec = prov.get(key)
        if isinstance(rec, dict) and isinstance(rec.get("provenance"), dict):
            name = f"{what} {rec.get('path', '')}".strip()
            out += recorded_sweeps(rec["provenance"], name if where == "the model" else f"{name}, of {where}")
    return out


def _real(p) -> str:
    return os.path.realpath(str(p))


def _inode(real: str):
    try:
        st = os.stat(real)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def training_overlap(rows, data_dir, recorded) -> list[dict]:
    """The manifest ``rows`` (of ``data_dir``) among the ``recorded`` sweeps: one dict per row and
    way it was seen, ``{"case", "path", "split", "seen_as", "in", "matched_by"}``. A row matches a
    recorded sweep of the same file (resolved path, or the same file by inode), or of a copy of it
    (the same :func:`file_fingerprint`), or of the same case name in the same dataset folder
    (resolved), or, for a legacy speckle-net, any row but ``val`` of a folder it trained on. Each path is resolved once (a model may record hundreds of sweeps)."""
    data = _real(data_dir)
    by_file, by_name, by_print, folders = {}, {}, {}, []
    for e in recorded:
        if e.get("fingerprint"):
            by_print.setdefault(e["fingerprint"], []).append(e)
        if e.get("path"):
            real = _real(e["path"])
            by_file.setdefault(real, []).append(e)
            ino = _inode(real)
            if ino is not None:
                by_file.setdefault(ino, []).append(e)
        if e.get("case") is not None and e.get("data") and _real(e["data"]) == data:
            by_name.setdefault(e["case"], []).append(e)
        if e.get("all_but_val") and e.get("data") and _real(e["data"]) == data:
            folders.append(e)
    out, seen = [], set()
    for r in rows:
        real = _real(r["path"])
        found = [(e, "the same file") for e in by_file.get(real, []) + by_file.get(_inode(real), [])]
        if by_print and not found:  # a copy under another name or folder: the same bytes at both ends
            found = [(e, "the same content (a copy: size and first and last MiB)")
                     for e in by_print.get(file_fingerprint(real), [])]
        found += [(e, "the same case name in the same dataset folder") for e in by_name.get(r["case"], [])]
        found += [({**e, "role": "val" if r["split"] == "val" else "train"},
                   "its dataset folder (dc2 train-speckle then trained on every row but split val)") for e in folders]
        for e, how in found:
            key = (r["case"], str(r["path"]), e["role"], e["where"])
            if key in seen:
                continue
            seen.add(key)
            out.append({"case": r["case"], "path": str(r["path"]), "split": r["split"], "seen_as": e["role"],
                        "in": e["where"], "matched_by": how})
    return out
