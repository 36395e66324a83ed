"""dc2 live: live sensorless reconstruction from an OpenIGTLink stream (PLUS Server, 3D Slicer)."""
from __future__ import annotations

NAME = "live"
HELP = "answer an OpenIGTLink IMAGE stream (PLUS, Slicer) with live poses, then reconstruct it"
DESCRIPTION = (
    "Connect as a client to an OpenIGTLink server (PLUS Server, or Slicer's OpenIGTLinkIF in server "
    "mode) and answer every IMAGE message of the image device with a TRANSFORM message: that frame's "
    "pose, estimated causally from the frames received so far (set it as the parent transform of the "
    "image node in Slicer). Stop after --frames, when the server closes, after --timeout s without an "
    "IMAGE, or on Ctrl-C / SIGTERM; then re-estimate the trajectory offline over the whole sweep and "
    "write what `dc2 reconstruct` writes (volume, segmentation, trajectory.csv, trajectory.igs.mha, "
    "report.json), plus trajectory_live.csv (the poses sent live). The pixel spacing is the IMAGE "
    "matrix's unless --calibration (a PLUS user's Image->Probe calibration) or --pixel-spacing gives it; "
    "--plus-settings applies a device set's VolumeReconstruction to the offline pass; --sweep-angle or "
    "--orientation-sensor (an IMU's TRANSFORM device) scales its tilt to the sweep's angle. Conventions: "
    "docs/live.md."
)


def configure(p):
    from .. import options as o
    from ..live import DEFAULT_PORT, IMAGE_DEVICE, TRANSFORM_DEVICE
    from ..progress import add_progress_argument

    p.add_argument("--host", default="127.0.0.1", help="OpenIGTLink server address (default 127.0.0.1)")
    p.add_argument("--port", type=o.POS_INT, default=DEFAULT_PORT, help=f"server port (default {DEFAULT_PORT})")
    p.add_argument("--out", required=True, help="output folder, written when the stream stops")
    p.add_argument("--image-device", default=IMAGE_DEVICE,
                   help=f"device name of the IMAGE messages to use (default {IMAGE_DEVICE})")
    p.add_argument("--transform-device", default=TRANSFORM_DEVICE,
                   help=f"device name of the TRANSFORM messages sent back (default {TRANSFORM_DEVICE})")
    p.add_argument("--frames", type=o.POS_INT, default=None, metavar="K", help="stop after K frames")
    p.add_argument("--timeout", type=o.POS_FLOAT, default=10.0, metavar="S",
                   help="seconds to wait for the server, for the first IMAGE and between IMAGEs (default 10)")
    o.add_arguments(p, o.LIVE_INPUT + o.PLUS + ("model", "sweep_angle_deg", "orientation_sensor", "device",
                                                "batch_size") + o.VOLUME + o.SEGMENTATION + o.OUTPUT)
    for action in p._actions:  # a stream's sensor is a device, not a recorded transform
        if action.dest == "orientation_sensor":
            action.help = ("the device name of an orientation sensor's (an IMU on the probe) TRANSFORM messages, as "
                           "PLUS Server streams it (e.g. OrientationSensorToTracker): the angle it turned from the "
                           "first to the last frame scales the offline trajectory's tilt (as --sweep-angle)")
    o.add_common_flags(p)
    add_progress_argument(p)


def run(args) -> int:
    import json
    import sys

    from ..errors import DC2Error
    from ..live import run_live
    from ..options import from_args
    from ..progress import Progress

    if args.port > 65535:
        raise DC2Error(f"--port must be between 1 and 65535, got {args.port}")
    from ..live import IGTL_NAME_BYTES

    for flag, name in (("--image-device", args.image_device), ("--transform-device", args.transform_device)):
        if not name.strip() or len(name.encode("utf-8")) > IGTL_NAME_BYTES:
            raise DC2Error(f"{flag} {name!r}: an OpenIGTLink device name holds 1 to {IGTL_NAME_BYTES} bytes")
    res = run_live(from_args(args), out_dir=args.out, host=args.host, port=args.port, image_device=args.image_device,
                   transform_device=args.transform_device, max_frames=args.frames, timeout=args.timeout,
                   progress=Progress(args.progress_format))
    live = res.report["live"]
    lat = live["latency_ms"] or {}
    summary = {"out": str(res.out_dir), "frames": res.frames, "transforms_sent": res.transforms_sent,
               "stopped": res.stopped, "latency_ms_median": lat.get("median"), "latency_ms_p95": lat.get("p95"),
               "reconstructed": res.report.get("volume") is not None}
    if args.progress_format == "jsonl":
        sys.stderr.write(json.dumps({"event": "done", **summary}) + "\n")
    else:
        print(json.dumps(summary))
    if res.error:
        print(f"dc2: error: {res.message} (what arrived is in {res.out_dir})", file=sys.stderr)
        return 2
    return 0
