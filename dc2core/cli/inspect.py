"""dc2 inspect: what DC2 reads from sweep files, before anything is run or written."""
from __future__ import annotations

import argparse

NAME = "inspect"
HELP = "say what DC2 reads from sweep files (format, frames, pixel size and its source, tracking, warnings)"
DESCRIPTION = (
    "Read each input as `dc2 reconstruct` and `dc2 compound` would (the same options), and print what "
    "was found: the format, the frames kept and left out, the frame size, the pixel size and where it "
    "came from, the timing, the tracking (its transforms, or why there is none), masks found beside "
    "it, the reader's notes and warnings, and whether compound and reconstruct can run on it. With "
    "--batch, each input is what `dc2 batch` takes and every case it lists is inspected. Writes "
    "nothing. Exit status 0 when every input was read, 2 when one could not be (its error is printed "
    "and the others are still inspected)."
)


def configure(p: argparse.ArgumentParser) -> None:
    from .. import options as o

    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="sweep files or folders (PLUS, Slicer .seq.nrrd / .mrb, DICOM, TUS-REC, NIfTI, video, ...)")
    p.add_argument("--json", action="store_true", help="one JSON object per input on stdout, one line each")
    p.add_argument("--batch", action="store_true",
                   help="each INPUT is what `dc2 batch` takes (a folder, a manifest CSV, a CD export's DICOMDIR): "
                        "inspect every case it lists, with the manifest's per-case columns")
    p.add_argument("--recursive", action="store_true",
                   help="with --batch: search a folder's subfolders at any depth, as `dc2 batch --recursive`")
    o.add_arguments(p, o.INPUT + o.SWEEP_FILES + ("orientation_sensor",))


def describe(path, opts) -> dict:
    """What :func:`dc2core.read_sweep` makes of ``path`` with ``opts`` (the keys of ``dc2 inspect --json``)."""
    import numpy as np

    from ..io import read_sweep
    from ..pipeline import read_kwargs
    from ..report import frame_centre_mm, sweep_angle_deg, sweep_length_mm

    s = read_sweep(path, masks="auto", tracking="optional", **read_kwargs(opts))
    m = s.meta
    h, w = s.shape
    ts = s.timestamps
    timing = None
    if ts is not None and len(ts) > 1:
        span = float(ts[-1] - ts[0])
        timing = {"duration_s": round(span, 4), "frames_per_s": round((len(ts) - 1) / span, 3) if span > 0 else None}
    tracking = None
    if s.poses is not None:
        tracking = {"pose_source": m.get("pose_source"), "world": m.get("world"),
                    "sweep_length_mm": round(sweep_length_mm(s.poses, frame_centre_mm(s)), 3),
                    "sweep_angle_deg": round(sweep_angle_deg(s.poses), 3)}
    why_untracked = m.get("tracking_unusable") or m.get("transforms_missing")
    if why_untracked:
        why_untracked = str(why_untracked).removeprefix(f"{m.get('source', path)}: ").removeprefix(f"{path}: ")
    if s.poses is None and m.get("tracked_frames") is not None:
        why_untracked = f"{len(m['tracked_frames'])} of {s.n_frames} frames have valid tracking"
    sensor = None
    if "orientation_sensor" in m:
        from ..errors import SweepError
        from ..pipeline import sensor_sweep_angle

        try:
            angle, span, _ = sensor_sweep_angle(s)
            sensor = {"name": m["orientation_sensor"]["name"], "sweep_angle_deg": round(angle, 3),
                      "frames": list(span), "valid_readings": int(m["orientation_sensor"]["ok"].sum())}
        except SweepError as e:
            sensor = {"name": m["orientation_sensor"]["name"], "error": str(e).removeprefix(f"{path}: ")}
    placeholder = bool(m.get("spacing_placeholder"))
    blockers = []
    if placeholder:
        blockers.append("the pixel spacing is a placeholder: pass --pixel-spacing or --calibration")
    if s.n_frames < 2:
        blockers.append("fewer than two frames")
    compound = blockers + ([] if s.poses is not None else ["no tracking" + (f" ({why_untracked})" if why_untracked
                                                                             else "")])
    out = {
        "input": str(path), "format": m.get("format"), "case": s.name,
        "frames": s.n_frames, "frames_in_file": int(m.get("n_frames_in_file", s.n_frames)),
        "dropped_frames": list(m.get("dropped_frames", [])),
        "frame_size": [int(w), int(h)],
        "pixel_spacing_mm": [float(v) for v in s.spacing], "spacing_source": m.get("spacing_source"),
        "spacing_placeholder": placeholder,
        "imaging_depth_mm": round(float(h * s.spacing[1]), 3),
        "intensity": m.get("intensity"),
        "timing": timing,
        "tracking": tracking, "untracked_because": None if s.poses is not None else why_untracked,
        "orientation_sensor": sensor,
        "masks": None if s.masks is None else int(np.count_nonzero(np.asarray(s.masks).reshape(s.n_frames, -1).any(1))),
        "warnings": list(m.get("read_warnings", [])),
        "note": m.get("note"),
        "compound": "yes" if not compound else "no: " + "; ".join(compound),
        "reconstruct": "yes" if not blockers else "no: " + "; ".join(blockers),
    }
    return out


def _lines(d: dict) -> list[str]:
    sx, sy = d["pixel_spacing_mm"]
    head = (f"case {d['batch_case']!r} (dc2 batch writes OUT/{d['batch_case']}/)" if d.get("batch_case")
            else f"case {d['case']!r}")
    out = [f"{d['input']}: {d['format']}, {head}",
           f"  frames        {d['frames']}" + (f" of {d['frames_in_file']} in the file (left out: "
                                                f"{len(d['dropped_frames'])})" if d["frames"] != d["frames_in_file"]
                                                else ""),
           f"  frame size    {d['frame_size'][0]} x {d['frame_size'][1]} pixels (width x height)",
           f"  pixel size    {sx:.6g} x {sy:.6g} mm from {d['spacing_source']}"
           + (" (a PLACEHOLDER)" if d["spacing_placeholder"] else "") + f"; imaging depth {d['imaging_depth_mm']:g} mm"]
    if d["intensity"]:
        out.append(f"  intensities   {d['intensity'].get('rule', d['intensity'])}")
    t = d["timing"]
    out.append("  timing        " + ("none" if not t else f"{t['duration_s']:g} s"
                                     + (f", {t['frames_per_s']:g} frames/s" if t["frames_per_s"] else "")))
    tr = d["tracking"]
    out.append("  tracking      " + (f"{tr['pose_source']} (world {tr['world'] or 'as the file gives it'}): sweep "
                                     f"{tr['sweep_length_mm']:g} mm, {tr['sweep_angle_deg']:g} deg" if tr else
                                     "none" + (f": {d['untracked_because']}" if d["untracked_because"] else "")))
    o = d.get("orientation_sensor")
    if o:
        out.append(f"  sensor        {o['name']}: " + (o["error"] if "error" in o else
                                                      f"sweep angle {o['sweep_angle_deg']:g} deg (frames "
                                                      f"{o['frames'][0]}-{o['frames'][1]}, {o['valid_readings']} valid "
                                                      "readings)"))
    if d.get("sweep_angle_given_deg") is not None:
        out.append(f"  sweep angle   {d['sweep_angle_given_deg']:g} deg given (the estimated tilt is scaled to it)")
    out.append("  masks         " + ("none found" if d["masks"] is None else f"{d['masks']} frames with a mask"))
    for w in d["warnings"]:
        out.append(f"  warning       {w}")
    said = d["warnings"] + [d["untracked_because"] or ""]
    rest = [n for n in (d["note"] or "").split("; ") if n and not n.startswith("tracking unusable")
            and not any(n in x for x in said)]  # what the lines above have not said already
    if rest:
        out.append(f"  note          {'; '.join(rest)}")
    out.append(f"  compound      {d['compound']}")
    out.append(f"  reconstruct   {d['reconstruct']}")
    return out


def run(args) -> int:
    import json
    import sys

    from ..errors import DC2Error
    from ..options import from_args

    opts = from_args(args)
    if args.recursive and not args.batch:
        print("dc2 inspect: error: --recursive goes with --batch", file=sys.stderr)
        return 2
    rc = 0
    jobs = []  # (path, options, case name or None)
    for path in args.inputs:
        if not args.batch:
            jobs.append((path, opts, None))
            continue
        from ..batch import case_options, list_cases

        try:
            cases = list_cases(path, recursive=args.recursive)
        except DC2Error as e:
            print(f"dc2: error: {e}", file=sys.stderr)
            rc = 2
            continue
        jobs += [(c["input"], case_options(opts, c), c["case"]) for c in cases]  # the rows' columns win
    for path, o, case in jobs:
        try:
            d = describe(path, o)
        except DC2Error as e:
            print(f"dc2: error: {e}" + (f" (case {case})" if case else ""), file=sys.stderr)
            rc = 2
            continue
        if case is not None:
            d["batch_case"] = case  # the name of its folder under dc2 batch's OUT
        d["sweep_angle_given_deg"] = o.sweep_angle_deg  # --sweep-angle, or a manifest row's sweep_angle_deg
        try:
            print(json.dumps(d) if args.json else "\n".join(_lines(d)))
            sys.stdout.flush()
        except BrokenPipeError:  # `dc2 inspect ... | head`: the reader has what it wanted
            import os

            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return rc
    return rc
