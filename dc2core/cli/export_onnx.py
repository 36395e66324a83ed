"""dc2 export-onnx: write the ONNX Runtime export of a network file beside it."""
from __future__ import annotations

import argparse

NAME = "export-onnx"
HELP = "export a motion or segmentation network (.safetensors) to ONNX, so inference on a CPU runs without torch"
DESCRIPTION = (
    "Write MODEL.onnx beside each MODEL.safetensors (a motion model of `dc2 train` / `dc2 calibrate`, or a "
    "segmentation model of `dc2 train-segmentation`). `dc2 reconstruct`, `batch`, `live`, `compound` and "
    "`evaluate` then run that network through ONNX Runtime on a CPU: the same outputs to about 1e-5, no torch "
    "import, and 2.5-3.5x faster forward passes on a small CPU (docs/benchmarks.md). The export records the "
    "SHA-256 of the weights it was made from; once they change it is ignored until exported again. "
    "DC2_BACKEND=torch in the environment always uses torch."
)


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("models", nargs="+", metavar="MODEL", help="network file(s) (.safetensors)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing export (default: refuse)")


def run(args) -> int:
    from ..onnx_inference import export_model

    for m in args.models:
        out = export_model(m, overwrite=args.overwrite)
        print(f"wrote {out}")
    return 0
