"""Batch export: many sweeps -> OUT/<case>/ + OUT/manifest.csv, resumable and isolated.

Each case is written by :func:`dc2core.pipeline.reconstruct` into a staged folder that is
renamed into place only when complete, so a crash leaves either a finished case or nothing
(stale staging folders are removed on the next run). A finished case is one whose folder
holds ``report.json`` made from the same input and options (its :data:`CASE_RECORD`). Workers
are separate processes; each loads the model once; a worker that dies fails its cases, and
Ctrl-C or SIGTERM stops the workers with the batch. One batch at a time writes to an OUT (a lock),
and the manifest is rewritten after every case.
"""
from __future__ import annotations

import csv
import os
import re
import shutil
import traceback
from pathlib import Path

from .errors import DC2Error

MANIFEST_FIELDS = ["case", "input", "status", "trust", "trust_reasons", "out_dir", "volume", "segmentation", "surface",
                   "prostate_cc", "final_drift_mm_p90", "sweep_length_mm", "sweep_angle_deg", "frames", "seconds",
                   "error"]


def _suffixes() -> tuple[str, ...]:
    """Compound suffixes first (``.igs.mha`` before ``.mha``), so a case name loses the whole suffix."""
    from .io.read import sweep_suffixes

    compound = (".igs.mha", ".seq.mha", ".igs.nrrd", ".seq.nrrd", ".seq.mrb")
    return compound + tuple(s for s in sweep_suffixes() if s not in compound)


def _case_name(path: Path) -> str:
    name = path.name
    for ext in _suffixes():
        if name.lower().endswith(ext):
            name = name[: -len(ext)]
            break
    # letters of any script kept (a scan named in Chinese or Cyrillic must not become '_____')
    return re.sub(r"[^\w.-]", "_", name) or "case"


def _pixel_spacing(text: str, src: Path) -> tuple[float, float] | None:
    """A manifest's ``pixel_spacing`` cell: "" or "SX SY" (mm; commas also separate)."""
    from .io.manifest import parse_pixel_spacing

    return parse_pixel_spacing(text, src)


def _sweep_angle(text: str, src: Path) -> float | None:
    """A manifest's ``sweep_angle_deg`` cell: "" (estimated) or the sweep's known rotation, degrees."""
    from .options import nonnegative_float

    if not text or not text.strip():
        return None
    try:
        return nonnegative_float(text.strip())
    except ValueError as e:
        raise DC2Error(f"sweep_angle_deg {e}", path=src) from None


def _transform_sequence(f: Path) -> bool:
    """A metafile that holds no images (``DimSize = 0 0 N``): a Slicer transform sequence, which
    belongs to an image sequence beside it and is not a case of its own."""
    if not f.name.lower().endswith((".mha", ".mhd")):
        return False
    from .errors import FileFormatError
    from .io import metafile

    try:
        return 0 in metafile.read_header(f).dims
    except (FileFormatError, OSError):
        return False  # unreadable: listed, and its row says why


def _is_dicom(f: Path) -> bool:
    from .io.dicom import is_dicom

    return is_dicom(f)


def _dicom_series(folder: Path, *, walking: bool = False) -> bool:
    """A folder :func:`dc2core.read_sweep` reads as a DICOM series (DICOM files, no frame images, no
    other sweep files). ``walking`` (``--recursive``, and the source folder itself): not one that holds
    multi-frame files, whose loops are its cases, or subfolders, which are searched."""
    from .errors import FileFormatError
    from .io.read import detect_format

    try:
        if detect_format(folder) != "dicom-series":
            return False
    except (FileFormatError, OSError):
        return False
    from .io.dicom import DICOM_SUFFIXES

    others = tuple(s for s in _suffixes() if s not in DICOM_SUFFIXES)
    if any(f.is_file() and not f.name.startswith(".") and f.name.lower().endswith(others) for f in folder.iterdir()):
        return False  # other sweeps beside a DICOM still or report: a folder of cases, not a series
    if walking:  # not one that holds cine loops, or folders (a patient's still beside its studies)
        from .io.dicom import dicom_files, image_frames

        return not any(f.is_dir() and not f.name.startswith(".") for f in folder.iterdir()) and not any(
            image_frames(f) > 1 for f in dicom_files(folder))
    return True


def _saved_scene(folder: Path) -> Path | None:
    """The ``.mrml`` of a folder a Slicer scene was saved to (*Save* with a directory: the scene file
    beside ``Data/``), when it holds exactly one; else None (a folder of frames or of other cases
    is not listed)."""
    try:
        mrml = [f for f in folder.iterdir() if f.is_file() and f.name.lower().endswith(".mrml")
                and not f.name.startswith(".")]
    except OSError:
        return None
    return mrml[0] if len(mrml) == 1 else None


def _manifest_rows(src: Path) -> tuple[list[str], list[dict]]:
    """A manifest's (header, rows) as spreadsheets save them (:func:`dc2core.io.manifest.read_csv_rows`)."""
    from .io.manifest import read_csv_rows

    try:
        header, rows = read_csv_rows(src)
        return list(header or []), rows
    except UnicodeDecodeError as e:
        raise DC2Error(f"a manifest must be UTF-8 text ({e})", path=src) from e


def _case(name: str, f: Path) -> dict:
    return {"case": name, "input": str(f), "masks": "auto", "transforms": None, "scene_image": None,
            "pixel_spacing": None, "sweep_angle_deg": None, "orientation_sensor": None}


def _find_dicomdir(folder: Path) -> Path | None:
    """A folder's ``DICOMDIR`` (a CD / PACS export's index), if it holds a real one."""
    from .io.dicom import is_dicomdir

    f = next((f for f in folder.iterdir() if f.is_file() and f.name.upper() == "DICOMDIR"), None)
    return f if f is not None and is_dicomdir(f) else None  # a file merely named so: listed as the rest


def _dicomdir_cases(dicomdir: Path, prefix: str = "", *, walking: bool = False) -> list[dict]:
    """The cine loops a DICOMDIR lists; none is refused, except ``walking`` (``--recursive``: an
    export of another modality below the source, an MRI's CD, gives no case)."""
    from .io.dicom import dicomdir_loops

    cases = [_case(prefix + name, f) for name, f in dicomdir_loops(dicomdir)]
    if not cases and not walking:
        raise DC2Error("its DICOMDIR lists no ultrasound cine loop (US Multi-frame image)", path=dicomdir)
    return cases


def _folder_cases(src: Path, prefix: str = "", *, walk_into=None) -> list[dict]:
    """The cases of one folder (see :func:`list_cases`); its other subfolders are passed to
    ``walk_into(folder)`` when given (``--recursive``), else left alone."""
    suffixes = _suffixes()
    from .io.dicom import DICOM_SUFFIXES, image_frames

    cases = []
    entries = sorted(src.iterdir())
    has_scene = any(f.is_file() and f.name.lower().endswith(".mrml") for f in entries)
    frames = {}  # a DICOM file's frame count, read once
    for f in entries:
        low = f.name.lower()
        if (f.is_file() and low.endswith(suffixes) and "_mask." not in low and "_transforms." not in low
                and not low.startswith(".")  # hidden: macOS's ._NAME resource files, staging files
                and not low.endswith(".raw") and not _transform_sequence(f)):
            if low.endswith(DICOM_SUFFIXES):
                frames[f] = image_frames(f)
            cases.append(_case(prefix + _case_name(f), f))
        elif (f.is_file() and not low.startswith(".") and f.name.upper() != "DICOMDIR" and not low.endswith(suffixes)
              and _is_dicom(f)):  # a PACS export names its files IM0001 or by UID: no extension to go by
            frames[f] = image_frames(f)
            cases.append(_case(prefix + _case_name(f), f))
        elif f.is_dir() and not low.startswith("."):
            scene = _saved_scene(f)  # a Slicer scene saved to a folder: NAME/NAME.mrml + NAME/Data/
            if scene is None and _dicom_series(f, walking=walk_into is not None):  # a file per frame
                scene = f
            if scene is not None:
                cases.append(_case(prefix + _case_name(f), scene))
            elif walk_into is not None and not (has_scene and low == "data") and not (
                    low == "transfs" and (src / "frames").is_dir()):
                # a scene's Data/ is the scene's; TUS-REC's transfs/SUB/SCAN.h5 are the poses of frames/SUB/SCAN.h5
                cases.extend(walk_into(f))
    if any(n > 1 for n in frames.values()) or len(frames) < len(cases):
        # a scanner's export folder: its cine loops (or other sweeps) beside stills (single frames), reports
        # and the like, which are no sweeps (as a DICOMDIR's loops are its cases)
        # (a file that cannot be read stays a case: its row in the manifest says why, nothing vanishes)
        cases = [c for c in cases if frames.get(Path(c["input"]), 2) > 1 or frames[Path(c["input"])] < 0]
    return cases


#: Longest case name, bytes: OUT/<case> is staged as ``.<case>.partial-XXXXXXXX`` and a file name may
#: hold 255 bytes; a name from a deep PACS path of UIDs can be longer.
MAX_CASE_NAME = 150


def _fit_name(name: str, limit: int = MAX_CASE_NAME) -> str:
    """``name``, or where it is longer than ``limit`` bytes its head and tail around a hash of the
    whole (deterministic, so a rerun finds its finished case)."""
    if len(name.encode()) <= limit:
        return name
    import hashlib

    h = hashlib.sha1(name.encode()).hexdigest()[:10]
    head, tail = name[:70], name[-70:]
    while len(f"{head}~{h}~{tail}".encode()) > limit:
        head, tail = head[:-1], tail[1:]
    return f"{head}~{h}~{tail}"


#: The ``command`` of a report.json that DC2 wrote (docs/outputs.md).
_DC2_REPORT_COMMANDS = {"reconstruct", "compound", "live"}


def _is_dc2_report(path: Path) -> bool:
    """Whether ``path`` is a report.json DC2 wrote (a JSON object with DC2's ``command`` and ``files``),
    not another tool's report of the same name."""
    import json

    try:
        if path.stat().st_size > 64 * 2**20:
            return False
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    if not isinstance(d, dict) or not isinstance(d.get("files"), dict):
        return False
    # DC2's command, or (reports of its first days, without one) the input and frames it read
    return d.get("command") in _DC2_REPORT_COMMANDS or ("input" in d and "frames" in d)


def _is_dc2_output(folder: Path) -> bool:
    """A folder ``--recursive`` does not walk into: DC2's own output (a case folder holds DC2's
    ``report.json``; a batch's OUT its ``manifest.csv``)."""
    if (folder / "report.json").is_file() and _is_dc2_report(folder / "report.json"):
        return True
    m = folder / "manifest.csv"
    if m.is_file():
        try:
            with open(m, newline="", encoding="utf-8-sig") as fh:
                header = next(csv.reader(fh), [])
        except (OSError, UnicodeDecodeError):
            return False
        return {"case", "status", "out_dir"} <= set(header)
    return False


#: Folders an operating system keeps on a drive (a USB stick's root): unreadable to its user (Linux's
#: ``lost+found``, Windows' ``System Volume Information``) or holding deleted files (the recycle bins).
_SYSTEM_FOLDERS = {"lost+found", "system volume information", "$recycle.bin", "recycler", "recycled"}


def _walk_cases(src: Path, exclude=()) -> list[dict]:
    """``--recursive``: the cases of ``src`` and of every folder below it, each named by its path
    below ``src`` with ``__`` between the parts (``P01/sweep2.mha`` -> ``P01__sweep2``). A folder that
    is a case (a saved scene, a DICOM series) or a CD export (a ``DICOMDIR``: its loops) is not
    walked further (one that lists no cine loop gives no case); neither are hidden folders, an
    operating system's (:data:`_SYSTEM_FOLDERS`), links to folders already walked, a scene's
    ``Data/``, TUS-REC's ``transfs/`` beside ``frames/`` (the poses of the scans there), ``exclude``
    (the batch's OUT) and DC2's own output folders."""
    seen = {src.resolve()}
    skip = {Path(e).resolve() for e in exclude}

    root = src.resolve()

    def walk(folder: Path) -> list[dict]:
        real = folder.resolve()
        if folder.is_symlink() and real.is_relative_to(root):
            return []  # a link to a folder of the source: walked under its own name, not the link's
        if real in seen or real in skip or folder.name.lower() in _SYSTEM_FOLDERS or _is_dc2_output(folder):
            return []
        seen.add(real)
        # letters of any script kept: patients' folders named in Chinese, Cyrillic, ... must not all become '__'
        prefix = "__".join(re.sub(r"[^\w.-]", "_", part) for part in folder.relative_to(src).parts) + "__"
        try:
            dicomdir = _find_dicomdir(folder)
            if dicomdir is not None:
                return _dicomdir_cases(dicomdir, prefix, walking=True)
            return _folder_cases(folder, prefix, walk_into=walk)
        except PermissionError as e:
            raise DC2Error(f"cannot list this folder below {src} ({e.strerror})", path=folder) from e

    return _folder_cases(src, walk_into=walk)


def list_cases(source, *, recursive: bool = False, exclude=()) -> list[dict]:
    """Cases of a folder (every file :func:`dc2core.read_sweep` reads, a DICOM file without an
    extension as PACS exports name them, every subfolder a Slicer scene was saved to, holding
    one ``.mrml``, and every subfolder of single-frame DICOM files, a series; a folder with a
    ``DICOMDIR``, or the DICOMDIR itself, gives the ultrasound cine loops it indexes; masks ``*_mask.*`` and
    hidden files and Slicer transform sequences excluded: ``*_transforms.*``, and any header-only ``.mha`` / ``.mhd``
    sequence, such as Slicer's ``ImageToReference-Sequence.seq.mha``) or a manifest CSV (columns ``path``,
    optional ``case``, ``mask_path``, ``transforms_path`` (a Slicer ``.seq.nrrd``'s transform
    sequence, e.g. ``ImageToReference-Sequence.seq.mha``), ``scene_image`` (a saved Slicer scene's
    image sequence, where it holds several), ``pixel_spacing`` and ``sweep_angle_deg``, the sweep's
    known rotation, e.g. from a stepper's log, or ``orientation_sensor``, the transform of the IMU
    the recording carries, to read it from).

    ``recursive``: a folder's other subfolders too, at any depth (:func:`_walk_cases`: a PACS export
    without a DICOMDIR, ``PATIENT/STUDY/SERIES/``, or a study's ``subject/sweep`` tree); ``exclude``:
    folders not to walk into (the batch's own OUT, when it lies inside the source)."""
    src = Path(source)
    if not src.exists():
        raise DC2Error("no such folder or manifest", path=src)
    cases = []
    dicomdir = src if src.is_file() and src.name.upper() == "DICOMDIR" else (
        _find_dicomdir(src) if src.is_dir() else None)
    if dicomdir is not None:  # a CD / PACS export: its index names the cine loops (DICOM/PA../ST../SE../IM..)
        cases = _dicomdir_cases(dicomdir)
    elif src.is_dir() and _dicom_series(src, walking=True):  # the folder is itself a series, one case
        cases = [_case(_case_name(src.resolve()), src)]
    elif src.is_dir():
        cases = _walk_cases(src, exclude) if recursive else _folder_cases(src)
    else:
        header, rows = _manifest_rows(src)
        if "path" not in header:
            raise DC2Error("a manifest needs a header with a 'path' column (and optional 'case', 'mask_path')", path=src)
        if not rows:
            raise DC2Error("the manifest lists no case: its header has no rows below it", path=src)
        for r in rows:
            p = Path(r["path"])
            if not p.is_absolute():
                p = src.parent / p
            m = r.get("mask_path") or "auto"
            if m != "auto" and not Path(m).is_absolute():
                m = str(src.parent / m)
            tf = (r.get("transforms_path") or "").strip() or None
            if tf is not None and not Path(tf).is_absolute():
                tf = str(src.parent / tf)
            sensor = (r.get("orientation_sensor") or "").strip() or None
            angle = _sweep_angle(r.get("sweep_angle_deg") or "", src)
            if sensor is not None and angle is not None:
                raise DC2Error(f"row {len(cases) + 2} gives both sweep_angle_deg and orientation_sensor: one says the "
                               "sweep's angle, the other where to read it", path=src)
            cases.append({"case": (r.get("case") or "").strip() or _case_name(p), "input": str(p), "masks": m, "transforms": tf,
                          "scene_image": (r.get("scene_image") or "").strip() or None,
                          "pixel_spacing": _pixel_spacing(r.get("pixel_spacing") or "", src),
                          "sweep_angle_deg": angle, "orientation_sensor": sensor})
    if not cases:
        if src.is_dir() and not recursive and any(f.is_dir() and not f.name.startswith(".") for f in src.iterdir()):
            raise DC2Error("holds no sweep files (its subfolders are not searched: --recursive searches them, "
                           "e.g. a PACS export's PATIENT/STUDY/SERIES folders)", path=src)
        raise DC2Error("holds no sweep files" + (" in it or in any folder below it" if recursive else ""), path=src)
    from .io.manifest import check_case_name

    if src.is_dir():  # names made from file and folder names: none too long for a folder name under OUT
        for c in cases:
            c["case"] = _fit_name(c["case"])
    if not src.is_dir():  # a folder's names come from its file names (no hidden files: see above)
        for k, c in enumerate(cases):
            # it names the case's folder under OUT: nothing that leaves OUT or hides there
            # (OUT/.x.partial-* are staging folders)
            c["case"] = check_case_name(c["case"], src, k + 2, names="it names the case's folder under --out",
                                        hidden_ok=False)
    folded = [c["case"].casefold() for c in cases]  # one folder on a case-insensitive disk (macOS, SMB shares)
    dup = sorted({c["case"] for c, f in zip(cases, folded) if folded.count(f) > 1}, key=str.casefold)
    if dup:
        def shown(c):
            p = Path(c["input"])
            try:
                return str(p.relative_to(src)) if src.is_dir() else str(p)
            except ValueError:
                return str(p)

        groups = sorted({n.casefold() for n in dup})
        which = "; ".join(f"{' / '.join(sorted({c['case'] for c in cases if c['case'].casefold() == g}))!r} "
                          f"({', '.join(shown(c) for c in cases if c['case'].casefold() == g)})" for g in groups[:5])
        more = f"; and {len(groups) - 5} more" if len(groups) > 5 else ""
        raise DC2Error(f"case names are not unique (upper and lower case alike): {which}{more}. Rename one, or list them in a manifest CSV with "
                       "a case column", path=src)
    return cases


def _check_manifest_target(path: Path) -> None:
    """``OUT/manifest.csv`` is replaced at the end of every run: refuse, before any work, one that
    is not a batch manifest (a dataset's manifest, which ``dc2 train`` reads, or the user's)."""
    if not path.exists():
        return
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            header = next(csv.reader(fh), [])
    except (OSError, UnicodeDecodeError):
        header = []
    if not {"case", "status", "out_dir"} <= set(header):
        raise DC2Error("exists and is not a dc2 batch manifest (columns: "
                       f"{', '.join(header[:8]) or 'none'}); batch writes OUT/manifest.csv: choose another --out",
                       path=path)


_WORKER: dict = {}


def _init_worker(threads: int, options):
    import os

    # Each worker's share of the cores, for ONNX Runtime's sessions and (when a network runs
    # through torch) setup_torch; torch itself is imported only if a network needs it.
    os.environ["DC2_THREADS"] = str(threads)
    from .estimators import load_estimator

    o = options
    _WORKER["options"] = o.with_(model=load_estimator(o.model, device=o.device, stride=o.stride,
                                                      batch_size=o.batch_size), overwrite=True)


def case_options(opts, case: dict):
    """``opts`` with a case's own columns of :func:`list_cases` (its pixel spacing, transform sequence,
    scene image, known sweep angle or orientation sensor), which win over the run's."""
    for key in ("pixel_spacing", "transforms", "scene_image"):
        if case.get(key):
            opts = opts.with_(**{key: case[key]})
    if case.get("sweep_angle_deg") is not None:  # the row's known angle wins over --sweep-angle / --orientation-sensor
        opts = opts.with_(sweep_angle_deg=case["sweep_angle_deg"], orientation_sensor=None)
    elif case.get("orientation_sensor"):  # and the row's sensor over both
        opts = opts.with_(orientation_sensor=case["orientation_sensor"], sweep_angle_deg=None)
    return opts


#: A finished case folder's record of what made it (its input's signature, the options' hash): a rerun
#: redoes a case whose input or options changed since (:func:`_finished_row`).
CASE_RECORD = "batch_case.json"


def _input_signature(path) -> str | None:
    """What identifies an input's content: a file's :func:`dc2core.provenance.file_fingerprint`; for a
    folder (a saved scene, a DICOM series) a hash of its files' names, sizes and modification times."""
    import hashlib

    from .provenance import file_fingerprint

    p = Path(path)
    if p.is_file():
        return file_fingerprint(p)
    if not p.is_dir():
        return None
    h = hashlib.sha256()
    for root, dirs, files in os.walk(p):
        dirs.sort()
        for f in sorted(files):
            q = Path(root) / f
            try:
                st = q.stat()
            except OSError:
                continue
            h.update(f"{q.relative_to(p)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode("utf-8", "surrogateescape"))
    return "dir:" + h.hexdigest()


#: The options that name files: hashed by the file's resolved path (a rerun from another folder
#: with the same files is the same case).
PATH_OPTIONS = ("model", "segmentation_model", "calibration", "plus_settings", "transforms")


def case_signature(case: dict, opts) -> dict:
    """The input and options a case's output is made from (written as :data:`CASE_RECORD`)."""
    import dataclasses
    import hashlib
    import json

    def where(v):  # a file named relative to the folder the batch ran in: the same file from any folder
        return str(Path(v).resolve()) if isinstance(v, (str, Path)) and v != "auto" and Path(v).exists() else v

    fields = {f.name: where(getattr(opts, f.name)) if f.name in PATH_OPTIONS else getattr(opts, f.name)
              for f in dataclasses.fields(opts)}
    text = json.dumps({"options": fields, "masks": str(where(case.get("masks") or ""))}, sort_keys=True, default=str)
    return {"input": str(Path(case["input"]).resolve()), "input_signature": _input_signature(case["input"]),
            "options_sha256": hashlib.sha256(text.encode()).hexdigest()}


def _run_case(case: dict, out_root: str) -> dict:
    import time

    from .pipeline import reconstruct

    t0 = time.perf_counter()
    out = Path(out_root) / case["case"]
    row = {"case": case["case"], **_row_paths(case, out)}
    opts = case_options(_WORKER["options"], case)
    try:
        rec = reconstruct(case["input"], opts, masks=case["masks"], out_dir=out)
        r = rec.report
        if case.get("signature"):  # what made it, so that a rerun knows when the input or options changed
            import json

            (out / CASE_RECORD).write_text(json.dumps(case["signature"], indent=1) + "\n")
        row.update(status="ok", error="", **_report_columns(r))
    except DC2Error as e:
        row.update(status="failed", error=str(e))
    except Exception as e:  # noqa: BLE001 - one broken case must never stop the others
        row.update(status="failed", error=f"{type(e).__name__}: {e} | {traceback.format_exc(limit=2).strip().splitlines()[-1]}")
    row["seconds"] = f"{time.perf_counter() - t0:.2f}"
    return row


def _report_columns(r: dict) -> dict:
    """The manifest columns read from a case's report.json."""
    files, trust, unc = r.get("files", {}), r.get("trust") or {}, r.get("uncertainty") or {}
    cc, p90 = r.get("prostate_volume_cc"), unc.get("final_drift_mm_p90")
    return {"volume": files.get("volume", ""), "segmentation": files.get("segmentation", ""),
            "surface": files.get("surface", ""),
            "prostate_cc": "" if cc is None else cc, "sweep_length_mm": f"{r.get('sweep_length_mm', 0):.2f}",
            "sweep_angle_deg": "" if r.get("sweep_angle_deg") is None else f"{r['sweep_angle_deg']:.2f}",
            "frames": r.get("frames", ""), "trust": trust.get("verdict", ""),
            "trust_reasons": " | ".join(trust.get("reasons", [])),
            "final_drift_mm_p90": "" if p90 is None else f"{p90:.2f}"}


def _finished_row(case: dict, out: Path, signature: dict | None = None) -> dict | None:
    """The manifest row of a case already done, or None: to do (no output, or one made from another
    input or other options than ``signature``'s; an output without a record is taken as done)."""
    import json

    rep = out / "report.json"
    if not rep.is_file():
        return None
    try:
        r = json.loads(rep.read_text())
    except (OSError, ValueError):
        return None
    if signature is not None and (out / CASE_RECORD).is_file():
        try:
            made = json.loads((out / CASE_RECORD).read_text())
        except (OSError, ValueError):
            made = None
        if made != signature:
            return None
    return {"case": case["case"], **_row_paths(case, out), "status": "ok", "seconds": "", "error": "",
            **_report_columns(r)}


def _row_paths(case: dict, out: Path) -> dict:
    """A manifest row's ``input`` and ``out_dir``: absolute, so that a pipeline reading
    ``OUT/manifest.csv`` from another folder than the batch ran in finds both (its ``volume`` and
    ``segmentation`` are file names inside ``out_dir``)."""
    return {"input": os.path.abspath(case["input"]), "out_dir": os.path.abspath(out)}


def run_batch(source, out_dir, *, workers: int = 1, redo: bool = False, progress_format: str = "auto",
              options=None, recursive: bool = False) -> dict:
    """Reconstruct every case with one :class:`dc2core.options.Options`; return counts and the manifest path.

    A manifest's ``pixel_spacing`` column ("SX SY" mm) overrides ``options.pixel_spacing`` for its case;
    its ``transforms_path`` column sets ``options.transforms`` for its case.
    """
    from .options import Options

    from .io.manifest import write_manifest
    from .progress import Progress

    out = Path(out_dir)
    if options is not None and options.orientation_sensor is not None and options.sweep_angle_deg is not None:
        raise DC2Error("give the sweep angle (--sweep-angle) or an orientation sensor to read it from "
                       "(--orientation-sensor), not both (a manifest's sweep_angle_deg column gives a case's own)")
    cases = list_cases(source, recursive=recursive, exclude=(out,))
    _check_manifest_target(out / "manifest.csv")
    out.mkdir(parents=True, exist_ok=True)
    lock = _lock(out)  # one batch at a time per OUT: another's staging folders are not stale
    kw = options if options is not None else Options()
    prog = Progress(progress_format)
    term = _exit_on_sigterm()  # SIGTERM (a supervisor's stop) ends the workers too, as Ctrl-C does
    try:
        for stale in list(out.glob(".*.partial-*")) + list(out.glob(".*.old-*")):
            shutil.rmtree(stale, ignore_errors=True)
        rows, todo = {}, []
        for c in cases:
            c = {**c, "signature": case_signature(c, case_options(kw, c))}
            had = (out / c["case"] / "report.json").is_file()
            done = None if redo else _finished_row(c, out / c["case"], c["signature"])
            if done:
                rows[c["case"]] = done
            else:
                if had and not redo:
                    prog.message(f"{c['case']}: its input or options changed since its output was written: redone")
                todo.append(c)
        skipped = len(rows)
        manifest = out / "manifest.csv"
        pending = {"status": "pending", "error": "not run yet (the batch was stopped before it)"}

        def write():
            write_manifest(manifest, MANIFEST_FIELDS, ({k: rows.get(c["case"], {"case": c["case"],
                                                                                **_row_paths(c, out / c["case"]),
                                                                                **pending}).get(k, "")
                                                        for k in MANIFEST_FIELDS} for c in cases))

        write()  # from the start: the cases to do are pending
        prog.stage("batch", len(todo))
        workers = max(1, min(workers, len(todo) or 1))
        threads = max(1, (os.cpu_count() or 1) // workers)
        if workers == 1:
            _init_worker(threads, kw)
            for i, c in enumerate(todo):
                rows[c["case"]] = _run_case(c, str(out))
                write()  # after every case: a batch stopped after hours leaves a manifest of what it did
                prog.update(i + 1, len(todo))
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed
            from concurrent.futures.process import BrokenProcessPool

            pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                       initargs=(threads, kw))
            try:
                futures = {pool.submit(_run_case, c, str(out)): c for c in todo}
                for i, fut in enumerate(as_completed(futures)):
                    c = futures[fut]
                    try:
                        rows[c["case"]] = fut.result()
                    except BrokenProcessPool:  # a worker killed (the out-of-memory killer): its cases fail, not hang
                        rows[c["case"]] = {"case": c["case"], **_row_paths(c, out / c["case"]), "status": "failed",
                                           "error": "a worker process died (killed, or out of memory?); the next run "
                                                    "redoes this case"}
                    write()
                    prog.update(i + 1, len(todo))
            except BaseException:  # Ctrl-C, SIGTERM's SystemExit: stop the workers too, not finish the queue
                for proc in list((getattr(pool, "_processes", None) or {}).values()):
                    proc.terminate()
                pool.shutdown(wait=False, cancel_futures=True)
                raise
            pool.shutdown(wait=True)
        prog.close()
        write()
        failed = sum(1 for c in cases if rows[c["case"]]["status"] != "ok")
    finally:
        term()
        lock.close()
    return {"ok": len(todo) - failed, "skipped": skipped, "failed": failed, "manifest": str(manifest)}


def _exit_on_sigterm():
    """Make SIGTERM raise ``SystemExit(143)`` in the main thread while a batch runs (so that its
    workers are stopped and its lock released, instead of the workers living on); returns the
    function that puts the previous handler back."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum, frame):  # noqa: ARG001 - signal's signature
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, previous)


def _lock(out: Path):
    """An exclusive lock on ``OUT/.dc2-batch.lock`` for this run (released when it ends, or dies); a
    second batch into the same OUT is refused with one line. Where ``fcntl`` is missing (Windows) no
    lock is taken."""
    fh = open(out / ".dc2-batch.lock", "a+")
    try:
        import fcntl
    except ImportError:
        return fh
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.seek(0)
        other = fh.read().strip()
        fh.close()
        raise DC2Error("another dc2 batch is writing to this folder" + (f" (process {other})" if other else "")
                       + ": wait for it to end, or choose another --out", path=out) from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"{os.getpid()}\n")
    fh.flush()
    return fh
