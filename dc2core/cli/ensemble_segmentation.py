"""dc2 ensemble-segmentation: one segmentation model that averages several trained ones."""
from __future__ import annotations

NAME = "ensemble-segmentation"
HELP = "combine segmentation models of one architecture into one file that averages their probabilities"
DESCRIPTION = (
    "Write OUT.safetensors: a segmentation model whose per-pixel probability is the mean of the given "
    "models' (each a best.safetensors of `dc2 train-segmentation`, trained apart: other seeds, data or "
    "augmentation; all with the same input size, context and channels). It is used like any segmentation "
    "model (--segmentation-model, or copied to dc2core/weights/prostate_seg.safetensors), costs one forward pass per "
    "member, and records each member's file, SHA-256 and provenance. Then `dc2 export-onnx OUT.safetensors` "
    "for ONNX Runtime inference. See docs/segmentation.md."
)


def configure(p) -> None:
    p.add_argument("models", nargs="+", metavar="MODEL", help="two or more segmentation models (.safetensors)")
    p.add_argument("--out", required=True, help="the ensemble to write (.safetensors)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT (default: refuse)")


def run(args) -> int:
    from pathlib import Path

    from ..errors import DC2Error
    from ..io.outputs import check_new_path
    from ..segmentation.model import ensemble_segmentation_models, load_segmentation_model, save_segmentation_model

    out = Path(args.out)
    if out.suffix != ".safetensors":
        raise DC2Error(f"--out must end in .safetensors, got {out.name}", path=out)
    check_new_path(out, overwrite=args.overwrite)  # before the members are read
    if any(Path(m).resolve() == out.resolve() for m in args.models):
        raise DC2Error("--out is one of the members; write the ensemble to a new file", path=out)
    model = ensemble_segmentation_models([load_segmentation_model(m) for m in args.models])
    save_segmentation_model(model, out, overwrite=args.overwrite)
    print(f"wrote {out}: an ensemble of {len(args.models)} networks")
    return 0
