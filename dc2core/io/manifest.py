"""The dataset manifest: ``DIR/manifest.csv``, one row per tracked sweep.

Columns: ``case, patient, split, path`` (required), ``mask_path`` (optional), any others
kept as they are. ``split`` is ``train``, ``val`` or ``test``; every patient stays in one
split. Paths are relative to DIR (or absolute). Training, segmentation training and
evaluation all read it here.
"""
from __future__ import annotations

import csv
from pathlib import Path

from ..errors import FileFormatError

REQUIRED_COLUMNS = ("case", "patient", "split", "path")
SPLITS = ("train", "val", "test")


def read_manifest(data_dir, *, required=REQUIRED_COLUMNS) -> list[dict]:
    """Rows of ``data_dir/manifest.csv``, validated, with ``path`` and ``mask_path`` absolute.

    ``mask_path`` is None when the column is absent or the cell empty. Raises
    :class:`FileFormatError` naming the file (and line) on any problem.
    """
    data_dir = Path(data_dir)
    man = data_dir / "manifest.csv"
    if not man.is_file():
        raise FileFormatError(f"no manifest.csv in the dataset folder (columns: {', '.join(REQUIRED_COLUMNS)}, "
                              "optional mask_path; `dc2 simulate-dataset` writes one)", path=data_dir)
    try:
        with open(man, newline="") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in required if c not in (reader.fieldnames or [])]
            if missing:
                raise FileFormatError(f"manifest lacks columns {missing}; found {reader.fieldnames}", path=man)
            raw = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise FileFormatError(f"cannot read the dataset manifest: {e}", path=man) from e
    rows = []
    for k, row in enumerate(raw, start=2):
        row = {key: (v or "").strip() for key, v in row.items() if key is not None}
        row["split"] = row["split"].lower()
        if row["split"] not in SPLITS:
            raise FileFormatError(f"line {k}: split must be one of {SPLITS}, got {row['split']!r}", path=man)
        if not row["path"]:
            raise FileFormatError(f"line {k}: empty path", path=man)
        for key in ("path", "mask_path"):
            v = row.get(key) or ""
            row[key] = str((data_dir / v).resolve()) if v else None
        rows.append(row)
    if not rows:
        raise FileFormatError("manifest lists no sweeps", path=man)
    split_of: dict[str, str] = {}
    for r in rows:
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
