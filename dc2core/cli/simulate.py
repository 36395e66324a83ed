"""``dc2 simulate``: one simulated tracked transrectal sweep with prostate masks."""
from __future__ import annotations

from ..options import NONNEG_FLOAT, NONNEG_INT, POS_INT


def add_family_arguments(parser) -> None:
    """--probe-family, --motion, --reversals (shared with simulate-dataset)."""
    from ..simulate.motion import MOTION_KINDS
    from ..simulate.probe import PROBE_FAMILIES

    parser.add_argument("--probe-family", choices=sorted(PROBE_FAMILIES), default=None,
                        help="a named probe model (fixed hardware, frequency, depth; per-exam grey levels drawn), "
                             "--probe values on top: " + "; ".join(f"{k}: {f.description}" for k, f in
                                                                   sorted(PROBE_FAMILIES.items())))
    parser.add_argument("--motion", choices=MOTION_KINDS, default=None,
                        help="sweep kind: freehand (tilt about the sphincter, the default) or fan (rocked about the "
                             "probe's head: tilt about the lateral axis dominates); default: the family's")
    parser.add_argument("--reversals", type=NONNEG_INT, default=None,
                        help="long reversals per sweep (0-5: the probe goes back over 10-25%% of the sweep, then on); "
                             "default: the family's, else none")


def add_appearance_arguments(parser) -> None:
    """--appearance, --appearance-mix (shared with simulate-dataset)."""
    from ..simulate.appearance import APPEARANCE_FAMILIES

    parser.add_argument("--appearance", choices=list(APPEARANCE_FAMILIES), default=None,
                        help="how the gland and its surroundings look (opt-in; default: classic, today's look): "
                             + "; ".join(f"{k}: {f.description}" for k, f in APPEARANCE_FAMILIES.items()))
    parser.add_argument("--appearance-mix", default=None, metavar="NAMES",
                        help="draw a family per case from NAMES: 'all', 'all-but:NAME[,NAME]' (one family held "
                             "out) or 'NAME,NAME,...'")


def appearance_choice(args):
    """(family or None, mix names or None) of the parsed --appearance / --appearance-mix."""
    from ..errors import DC2Error
    from ..simulate.appearance import parse_mix

    if args.appearance and args.appearance_mix:
        raise DC2Error("--appearance and --appearance-mix both choose the look: give one")
    return args.appearance, (parse_mix(args.appearance_mix) if args.appearance_mix else None)


NAME = "simulate"
HELP = "simulate one tracked transrectal sweep (frames, poses, prostate masks) into NAME.igs.mha"
DESCRIPTION = (HELP + ". Writes NAME.igs.mha (frames + ImageToReferenceTransform), NAME_mask.igs.mha and "
               "NAME.json (patient, prostate volume, seed, probe). Deterministic for a seed.")


def configure(parser):
    from ..progress import add_progress_argument

    parser.add_argument("--out", required=True, help="output NAME.igs.mha")
    parser.add_argument("--frames", type=POS_INT, default=100, help="number of frames (default 100)")
    parser.add_argument("--seed", type=NONNEG_INT, default=0, help="case seed (default 0)")
    parser.add_argument("--patient-seed", type=NONNEG_INT, default=None, help="synthetic patient (default: the case seed)")
    parser.add_argument("--height", type=POS_INT, default=480, help="frame rows (default 480)")
    parser.add_argument("--width", type=POS_INT, default=640, help="frame columns (default 640)")
    parser.add_argument("--probe", nargs="*", metavar="KEY=VALUE", default=[],
                        help="fix probe settings (others are drawn from the documented ranges), "
                             "e.g. center_frequency_mhz=6.5 fan_angle_deg=130")
    parser.add_argument("--default-probe", action="store_true",
                        help="start from the default (C9-5-like) settings instead of drawing them")
    add_family_arguments(parser)
    add_appearance_arguments(parser)
    parser.add_argument("--orientation-sensor", action="store_true",
                        help="the probe carries an IMU: write its readings per frame as PLUS records them, "
                             "OrientationSensorToTrackerTransform (a random mount on the probe; for dc2 reconstruct "
                             "--orientation-sensor OrientationSensorToTracker)")
    parser.add_argument("--sensor-bias", type=NONNEG_FLOAT, default=0.0, metavar="DEG_PER_S",
                        help="with --orientation-sensor: its gyroscope bias, deg/s (default 0: exact)")
    parser.add_argument("--sensor-noise", type=NONNEG_FLOAT, default=0.0, metavar="DEG",
                        help="with --orientation-sensor: its white noise per reading, deg (default 0)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output files")
    add_progress_argument(parser)


def run(args) -> int:
    from pathlib import Path

    import numpy as np

    from ..errors import DC2Error
    from ..io.outputs import check_new_path
    from ..io.plus_writer import mask_path
    from ..progress import Progress

    out = Path(args.out)
    if (args.sensor_bias or args.sensor_noise) and not args.orientation_sensor:
        raise DC2Error("--sensor-bias and --sensor-noise describe the --orientation-sensor: give it too")
    if not out.name.lower().endswith(".mha"):
        raise DC2Error("--out must name a .igs.mha file", path=out)
    if args.frames < 1:
        raise DC2Error(f"--frames must be >= 1, got {args.frames}")
    from ..simulate.probe import ProbeConfig, parse_overrides

    from ..simulate.probe import family_motion

    overrides = parse_overrides(args.probe)
    if args.probe_family and args.default_probe:
        raise DC2Error("--probe-family and --default-probe both choose the probe: give one")
    motion, reversals = family_motion(args.probe_family, args.motion, args.reversals)
    look, mix = appearance_choice(args)
    if mix:
        from ..simulate.appearance import family_for_case

        look = family_for_case(mix, args.seed)
    if args.probe_family:
        from ..simulate.case import probe_for_family

        probe = probe_for_family(args.probe_family, args.seed, height=args.height, width=args.width)
        probe = probe.with_overrides(overrides)
    elif args.default_probe:
        probe = ProbeConfig(height=args.height, width=args.width).with_overrides(overrides)
    else:
        from ..simulate.case import probe_for_seed

        probe = probe_for_seed(args.seed, height=args.height, width=args.width).with_overrides(overrides)
    from ..simulate.dataset import write_case

    name = out.name[: -len(".igs.mha")] if out.name.lower().endswith(".igs.mha") else out.name[:-4]
    side = out.with_name(name + ".json")
    for p in (out, mask_path(out), side):
        check_new_path(p, overwrite=args.overwrite)
    from ..runtime import setup_torch
    from ..simulate import simulate_sweep

    setup_torch()
    prog = Progress(args.progress_format).stage("simulate", args.frames)
    sweep = simulate_sweep(args.seed, n_frames=args.frames, probe=probe, height=args.height, width=args.width,
                           patient_seed=args.patient_seed, name=name, motion=motion, reversals=reversals,
                           appearance=look, progress=prog.update)
    if args.probe_family:
        sweep.meta["probe_family"] = args.probe_family
    prog.close()
    if not out.name.lower().endswith(".igs.mha"):
        raise DC2Error("--out must end in .igs.mha", path=out)
    transforms = None
    if args.orientation_sensor:
        from ..simulate.imu import NAME as SENSOR, orientation_readings

        times = sweep.timestamps if sweep.timestamps is not None else np.arange(sweep.n_frames, dtype=float)
        transforms = {SENSOR: orientation_readings(sweep.poses, times, bias_deg_s=args.sensor_bias,
                                                   noise_deg=args.sensor_noise, rng=args.seed)}
        sweep.meta["imu"] = {"transform": SENSOR, "bias_deg_s": args.sensor_bias, "noise_deg": args.sensor_noise}
    write_case(sweep, out.parent if str(out.parent) else Path("."), name, overwrite=args.overwrite,
               transforms=transforms)
    look_note = f", appearance {look}" if look else ""
    print(f"{out}: {sweep.n_frames} frames {sweep.shape[0]}x{sweep.shape[1]}, spacing {sweep.spacing[0]:.4f} mm, "
          f"prostate {sweep.meta['prostate_cc']:.1f} cc ({sweep.meta['patient_id']}){look_note}")
    return 0
