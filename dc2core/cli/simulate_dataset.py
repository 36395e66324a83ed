"""``dc2 simulate-dataset``: many simulated cases, a manifest, patient-wise splits."""
from __future__ import annotations

from ..options import NONNEG_INT, POS_INT

NAME = "simulate-dataset"
HELP = "simulate P patients x K sweeps into a folder with manifest.csv (train/val/test by patient)"
DESCRIPTION = (HELP + ". Resumable: cases already complete are kept. Parallel with --workers.")


def configure(parser):
    from ..progress import add_progress_argument

    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--patients", type=POS_INT, required=True, help="number of synthetic patients")
    parser.add_argument("--sweeps-per-patient", type=POS_INT, default=1, help="sweeps per patient (default 1)")
    parser.add_argument("--seed", type=NONNEG_INT, default=0, help="dataset seed (default 0)")
    parser.add_argument("--workers", type=POS_INT, default=1, help="worker processes (default 1)")
    parser.add_argument("--frames", type=POS_INT, nargs="+", default=[60, 300], metavar="N",
                        help="frames per case: N, or MIN MAX (default 60 300)")
    parser.add_argument("--height", type=POS_INT, default=480, help="frame rows (default 480)")
    parser.add_argument("--width", type=POS_INT, default=640, help="frame columns (default 640)")
    parser.add_argument("--probe", nargs="*", metavar="KEY=VALUE", default=[],
                        help="probe settings fixed for every case (others drawn per case)")
    parser.add_argument("--one-probe", action="store_true",
                        help="one probe model for every case, as in a clinical dataset: the hardware settings "
                             "(radius, fan angle, apertures, elevation focus, pulse) fixed to the defaults or "
                             "to --probe values; frequency, depth, gain, dynamic range, TGC still vary")
    from .simulate import add_appearance_arguments, add_family_arguments

    add_family_arguments(parser)
    add_appearance_arguments(parser)
    parser.add_argument("--overwrite", action="store_true", help="discard the folder's content and start again")
    add_progress_argument(parser)


def run(args) -> int:
    from ..errors import DC2Error
    from ..progress import Progress
    from ..simulate.probe import one_probe_overrides, parse_overrides

    if len(args.frames) not in (1, 2):
        raise DC2Error(f"--frames takes N or MIN MAX, got {len(args.frames)} values")
    frames = args.frames[0] if len(args.frames) == 1 else tuple(args.frames)
    if min(args.frames) < 1:
        raise DC2Error(f"--frames must be >= 1, got {args.frames}")
    from ..simulate import simulate_dataset

    from ..simulate.probe import family_motion

    overrides = parse_overrides(args.probe)
    if args.one_probe and args.probe_family:
        raise DC2Error("--one-probe fixes the hardware to the defaults and --probe-family to the family's: give one")
    if args.one_probe:
        overrides = one_probe_overrides(overrides)
    motion, reversals = family_motion(args.probe_family, args.motion, args.reversals)
    from .simulate import appearance_choice

    look, mix = appearance_choice(args)
    prog = Progress(args.progress_format)
    manifest = simulate_dataset(args.out, args.patients, args.sweeps_per_patient, args.seed, args.workers,
                                frames=frames, height=args.height, width=args.width,
                                probe_overrides=overrides, probe_family=args.probe_family, motion=motion,
                                reversals=reversals, appearance=look, appearance_mix=mix,
                                overwrite=args.overwrite, progress=prog)
    print(f"{manifest}: {args.patients * args.sweeps_per_patient} cases")
    return 0
