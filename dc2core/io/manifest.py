"""The dataset manifest: ``DIR/manifest.csv``, one row per tracked sweep.

Columns: ``case, patient, split, path`` (required), ``mask_path`` (optional), and what a sweep
file needs to be read that it does not carry itself, per row as ``dc2 batch``'s manifest has them
(optional; :func:`read_row_sweep` passes them to :func:`dc2core.io.read_sweep`):
``calibration_path`` (a PLUS device set, ``.tfm``/``.h5``, 4x4 text or TUS-REC ``calib_matrix.csv``:
``calibration=``), ``transforms_path`` (a Slicer ``.seq.nrrd``'s transform sequence), ``pixel_spacing``
("SX SY" mm: videos, image folders) and ``poses_csv`` (a video's or an image folder's poses). Any
other columns are kept as they are. ``split`` is ``train``, ``val`` or ``test``; every patient stays
in one split. Paths are relative to DIR (or absolute). Case names are unique and plain (no ``/``:
evaluation writes ``motion/<case>.csv``). A manifest saved by a spreadsheet reads too (a UTF-8
byte-order mark, ``;`` or tab between cells). Training, segmentation training and evaluation all
read it here.
"""
from __future__ import annotations

import csv
from pathlib import Path

from ..errors import FileFormatError

REQUIRED_COLUMNS = ("case", "patient", "split", "path")
SPLITS = ("train", "val", "test")
#: Optional per-row file columns, made absolute like ``path``.
PATH_COLUMNS = ("mask_path", "calibration_path", "transforms_path", "poses_csv")


def read_csv_rows(path: Path) -> tuple[list[str], list[dict]]:
    """(header, rows) of a CSV as spreadsheets save one: a UTF-8 byte-order mark (Excel's "CSV
    UTF-8"), ``,`` ``;`` or tab between cells (the header line decides), spaces around names and
    cells stripped. Rows are dicts; a row with extra cells has them under ``None``."""
    text = Path(path).read_text(encoding="utf-8-sig")
    lines = text.splitlines()
    first = lines[0] if lines else ""
    delim = max(",;\t", key=first.count) if first else ","
    reader = csv.DictReader(lines, delimiter=delim)
    header = [(h or "").strip() for h in (reader.fieldnames or [])]
    reader.fieldnames = header
    rows = [{k: (v.strip() if isinstance(v, str) else v) for k, v in r.items()} for r in reader]
    return header, rows


#: The longest case name (bytes): it names a folder or files, whose names hold 255 bytes with room
#: for what is added to them (``.partial-PID``, ``_mask.igs.mha``).
MAX_NAME_BYTES = 200


def check_case_name(name: str, path, line: int, *, names: str, hidden_ok: bool = True) -> str:
    """A case name names files or a folder (``names``, for the message): refuse an empty one, ``.``,
    ``..``, a path separator or NUL, and with ``hidden_ok=False`` any leading dot.

    Raises:
        FileFormatError: naming ``path`` and the line.
    """
    bad = (not name or name in (".", "..") or any(ch in name for ch in "/\\\0")
           or (not hidden_ok and name.startswith(".")))
    if bad:
        raise FileFormatError(f"line {line}: case name {name!r} is not a plain name ({names}): no '/', '\\', "
                              + ("" if hidden_ok else "leading '.', ") + "or empty name", path=path)
    if len(name.encode("utf-8")) > MAX_NAME_BYTES:  # a file or folder name holds 255 bytes, with room for suffixes
        raise FileFormatError(f"line {line}: case name {name[:40]!r}... is {len(name.encode('utf-8'))} bytes; at most "
                              f"{MAX_NAME_BYTES} ({names})", path=path)
    return name


def parse_pixel_spacing(text: str, path, *, where: str = "", max_mm: float | None = None):
    """A manifest's ``pixel_spacing`` cell, "SX SY" mm (',' or ';' also separate), or None when
    empty; ``where`` prefixes the message (e.g. ``"line 3: "``), ``max_mm`` bounds each value.

    Raises:
        FileFormatError: naming ``path``.
    """
    from ..options import positive_float

    if not text or not text.strip():
        return None
    parts = text.replace(",", " ").replace(";", " ").split()
    try:
        if len(parts) != 2:
            raise ValueError
        v = positive_float(parts[0]), positive_float(parts[1])
    except ValueError:
        v = None
    if v is None or (max_mm is not None and max(v) >= max_mm):
        raise FileFormatError(f"{where}pixel_spacing must be two numbers 'SX SY' in mm"
                              + (f", each below {max_mm:g}" if max_mm is not None else "") + f", got {text!r}",
                              path=path)
    return v


def row_read_kwargs(row: dict) -> dict:
    """The :func:`dc2core.io.read_sweep` keywords a manifest row's optional columns give."""
    args = {"calibration": row.get("calibration_path"), "transforms": row.get("transforms_path"),
            "spacing": row.get("pixel_spacing"), "poses_csv": row.get("poses_csv"),
            "scene_image": (row.get("scene_image") or "").strip() or None}
    return {k: v for k, v in args.items() if v is not None}


def read_row_sweep(row: dict, *, masks=None, **kw):
    """:func:`dc2core.io.read_sweep` of one manifest row, with the row's ``calibration_path``,
    ``transforms_path``, ``pixel_spacing``, ``poses_csv`` and ``scene_image`` (``kw`` adds or overrides)."""
    from .read import read_sweep

    return read_sweep(row["path"], masks=masks, **{**row_read_kwargs(row), **kw})


def read_manifest(data_dir, *, required=REQUIRED_COLUMNS) -> list[dict]:
    """Rows of ``data_dir/manifest.csv``, validated, with ``path`` and ``mask_path`` absolute.

    ``mask_path`` is None when the column is absent or the cell empty. Raises
    :class:`FileFormatError` naming the file (and line) on any problem.
    """
    data_dir = Path(data_dir)
    man = data_dir / "manifest.csv"
    if data_dir.is_file():
        raise FileFormatError("--data is the dataset folder that holds manifest.csv, not a file"
                              + (f": give {data_dir.parent}" if data_dir.name == "manifest.csv" else ""), path=data_dir)
    if not man.is_file():
        raise FileFormatError(f"no manifest.csv in the dataset folder (columns: {', '.join(REQUIRED_COLUMNS)}, "
                              "optional mask_path; `dc2 simulate-dataset` writes one)", path=data_dir)
    try:
        header, raw = read_csv_rows(man)
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise FileFormatError(f"cannot read the dataset manifest: {e}", path=man) from e
    missing = [c for c in required if c not in header]
    if missing:
        raise FileFormatError(f"manifest lacks columns {missing}; found {header}", path=man)
    rows, seen = [], {}
    for k, row in enumerate(raw, start=2):
        row = {key: (v or "").strip() for key, v in row.items() if key is not None}
        row["split"] = row["split"].lower()
        if row["split"] not in SPLITS:
            raise FileFormatError(f"line {k}: split must be one of {SPLITS}, got {row['split']!r}", path=man)
        if not row["path"]:
            raise FileFormatError(f"line {k}: empty path", path=man)
        case = check_case_name(row["case"], man, k, names="it names the case's files, e.g. motion/<case>.csv")
        if case in seen:
            raise FileFormatError(f"line {k}: case {case!r} is listed twice (lines {seen[case]} and {k}): case "
                                  "names must be unique", path=man)
        seen[case] = k
        for key in ("path",) + PATH_COLUMNS:
            v = row.get(key) or ""
            row[key] = str((data_dir / v).resolve()) if v else None
        row["pixel_spacing"] = parse_pixel_spacing(row.get("pixel_spacing") or "", man, where=f"line {k}: ", max_mm=100)
        rows.append(row)
    if not rows:
        raise FileFormatError("manifest lists no sweeps", path=man)
    split_of: dict[str, str] = {}
    file_of: dict[str, dict] = {}
    for r in rows:
        other = file_of.setdefault(r["path"], r)
        if other["split"] != r["split"]:  # one sweep trained on and scored as held out
            raise FileFormatError(f"cases {other['case']!r} ({other['split']}) and {r['case']!r} ({r['split']}) are "
                                  f"the same file {r['path']}: a sweep belongs to one split", path=man)
        if split_of.setdefault(r["patient"], r["split"]) != r["split"]:
            raise FileFormatError(f"patient {r['patient']!r} appears in both {split_of[r['patient']]} and "
                                  f"{r['split']}: split by patient", path=man)
    return rows


def write_manifest(path, fieldnames, rows) -> Path:
    """Write ``rows`` (dicts) as a CSV at ``path`` atomically (replacing an older manifest)."""
    from .outputs import atomic_file

    with atomic_file(path, overwrite=True) as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(fieldnames), extrasaction="ignore")
            w.writeheader()
            for r in rows:
                w.writerow(r)
    return Path(path)
