"""The networks at inference through ONNX Runtime: on a CPU, ``dc2 reconstruct`` never imports torch.

Why: on the project's 2-vCPU machine ``import torch`` alone takes 1.4-1.7 s of a 5-6 s
reconstruction, and ONNX Runtime runs the two bundled networks 2.5-3.5x faster than torch's CPU
kernels (measured by ``python -m benchmarks.run --only bench_model``), for outputs equal to 1e-5.
Training, fine-tuning and the GPU stay with torch.

Files: a network file ``X.safetensors`` (motion or segmentation) may have an export ``X.onnx``
beside it, written by ``dc2 export-onnx X.safetensors`` (the bundled networks ship theirs). The
export's metadata holds the SHA-256 of the safetensors file it was made from; an export that no
longer matches (the weights were retrained since) is not used, and the torch network runs as
before. Nothing else of the model (its config, label scale, training ranges, provenance) is
duplicated: it is read from the safetensors header, without torch.

Which runs (:func:`wants_onnx`): the environment variable ``DC2_BACKEND`` = ``auto`` (default:
ONNX Runtime when the device is the CPU, i.e. ``--device cpu``, or ``auto`` on a machine without
an NVIDIA driver, and a matching export exists), ``torch`` (always torch) or ``onnx`` (ONNX or a
clear error).
"""
from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np

from .errors import DC2Error, ModelError

__all__ = ["BACKENDS", "onnx_companion", "wants_onnx", "open_session", "safetensors_header", "export_model"]

BACKENDS = ("auto", "torch", "onnx")
#: The ONNX opset of the exports (ONNX Runtime >= 1.12 runs it).
OPSET = 17
_SHA_KEY = "dc2_source_sha256"


def onnx_companion(path) -> Path:
    """Where the export of a network file lives: ``X.safetensors`` -> ``X.onnx``."""
    return Path(path).with_suffix(".onnx")


def backend_choice() -> str:
    choice = os.environ.get("DC2_BACKEND", "auto").strip().lower() or "auto"
    if choice not in BACKENDS:
        raise DC2Error(f"DC2_BACKEND must be one of {', '.join(BACKENDS)}, got {choice!r}")
    return choice


def _gpu_visible() -> bool:
    """Whether CUDA could be there, without importing torch: CUDA needs the NVIDIA driver."""
    return os.path.exists("/proc/driver/nvidia/version")


def wants_onnx(device) -> bool:
    """Whether a network for ``device`` ("auto", None, "cpu", "cuda", "cuda:N", a torch.device)
    should run through ONNX Runtime (when a matching export exists)."""
    choice = backend_choice()
    dev = device if device is None or isinstance(device, str) else getattr(device, "type", str(device))
    dev = (dev or "auto").lower()
    if choice == "torch":
        return False
    if dev not in ("auto", "cpu"):
        if choice == "onnx":
            raise DC2Error(f"DC2_BACKEND=onnx runs the networks on the CPU only, and --device {dev} was asked for")
        return False
    return choice == "onnx" or dev == "cpu" or not _gpu_visible()


def safetensors_header(path) -> dict:
    """A safetensors file's header (``__metadata__`` and each tensor's dtype, shape, offsets),
    read without torch. ModelError when the file is missing or is not safetensors."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            raw = fh.read(8)
            if len(raw) != 8:
                raise ValueError("shorter than a safetensors header")
            (n,) = struct.unpack("<Q", raw)
            if n > 100_000_000 or n > p.stat().st_size - 8:
                raise ValueError(f"header length {n} does not fit the file")
            header = json.loads(fh.read(n))
        if not isinstance(header, dict):
            raise ValueError("the header is not a JSON object")
        return header
    except FileNotFoundError:
        raise ModelError("model file not found", path=p) from None
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise ModelError(f"not a readable safetensors model file ({e})", path=p) from e


def n_parameters(header: dict) -> int:
    """Parameters counted from a safetensors header (batch-norm buffers left out)."""
    total = 0
    for name, t in header.items():
        if name == "__metadata__" or name.endswith(("num_batches_tracked", "running_mean", "running_var")):
            continue
        total += int(np.prod(t.get("shape", [])))
    return total


def open_session(source, *, threads: int | None = None):
    """(session, None) for the usable export of ``source`` (a ``.safetensors`` file), or (None, why not).

    Args:
        threads: intra-op threads (default ``DC2_THREADS`` or every CPU). The pool does not spin
            while idle, so the registration and compounding threads beside it keep their core.
    """
    export = onnx_companion(source)
    if not export.is_file():
        return None, f"no ONNX export beside it ({export.name}; `dc2 export-onnx {Path(source).name}` writes one)"
    try:
        import onnxruntime as ort
    except ImportError:
        return None, "onnxruntime is not installed"
    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, threads or int(os.environ.get("DC2_THREADS", "0")) or (os.cpu_count() or 1))
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3
    try:
        sess = ort.InferenceSession(str(export), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - onnxruntime raises its own types for damaged files
        raise ModelError(f"not a readable ONNX export ({type(e).__name__}: {e}); delete it or run "
                         f"`dc2 export-onnx` again", path=export) from e
    from .segmentation.model import file_sha256

    made_from = sess.get_modelmeta().custom_metadata_map.get(_SHA_KEY)
    if made_from != file_sha256(source):
        return None, (f"{export.name} was exported from other weights than {Path(source).name} "
                      f"(run `dc2 export-onnx {Path(source).name}` again)")
    return sess, None


def session_or_reason(source, device, *, threads: int | None = None):
    """:func:`open_session` when :func:`wants_onnx`; (None, None) when torch was chosen.
    With ``DC2_BACKEND=onnx`` a missing or stale export is a ModelError."""
    if not wants_onnx(device):
        return None, None
    sess, why = open_session(source, threads=threads)
    if sess is None and backend_choice() == "onnx":
        raise ModelError(f"DC2_BACKEND=onnx, but {why}", path=source)
    return sess, why


def _motion_export(path):
    import torch

    from .checkpoint import load_motion_model

    model = load_motion_model(path, device="cpu")

    class MotionOnly(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, x):
            return self.net(x).motion

    example = torch.zeros(2, 1, model.n_frames, model.size, model.size)
    return MotionOnly(model.net).eval(), example, ("windows", "motion")


def _segmentation_export(path):
    import torch

    from .segmentation.model import load_segmentation_model

    model = load_segmentation_model(path, device="cpu", backend="torch")
    c = model.config
    return model.net.eval(), torch.zeros(2, c.in_channels, c.size, c.size), ("frames", "logits")


def export_model(path, out=None, *, overwrite: bool = True) -> Path:
    """Export a DC2 network file (motion or segmentation ``.safetensors``) to ONNX beside it
    (or to ``out``), with the SHA-256 of ``path`` in its metadata. Needs torch and onnx.
    Returns the written file."""
    from .checkpoint import FORMAT as MOTION_FORMAT
    from .segmentation.model import FORMAT as SEG_FORMAT

    path = Path(path)
    meta = safetensors_header(path).get("__metadata__") or {}
    try:
        fmt = json.loads(meta.get("dc2", "{}")).get("format")
    except (json.JSONDecodeError, AttributeError):
        fmt = None
    if fmt == MOTION_FORMAT:
        net, example, (inp, outp) = _motion_export(path)
    elif fmt == SEG_FORMAT:
        net, example, (inp, outp) = _segmentation_export(path)
    else:
        raise ModelError(f"not a DC2 motion or segmentation network (format {fmt!r})", path=path)
    out = Path(out) if out is not None else onnx_companion(path)
    return write_export(net, (example,), [inp], [outp], {inp: {0: "batch"}, outp: {0: "batch"}}, path, fmt, out,
                        overwrite=overwrite)


def write_export(net, example, input_names, output_names, dynamic_axes, source, fmt: str, out, *,
                 overwrite: bool = True, source_name: str | None = None) -> Path:
    """Export the torch module ``net`` (inputs ``example``) to ONNX at ``out``, atomically, with the
    SHA-256 of the weights file ``source`` it was made from (what :func:`open_session` checks) and
    its name (``source_name``: the name it will have, when ``source`` is still a temporary file)."""
    import io
    import warnings

    import onnx
    import torch

    from .io.outputs import atomic_file
    from .segmentation.model import file_sha256

    source, out = Path(source), Path(out)
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(net, tuple(example), buf, input_names=list(input_names), output_names=list(output_names),
                          opset_version=OPSET, dynamic_axes=dynamic_axes, dynamo=False, do_constant_folding=True)
    proto = onnx.load_from_string(buf.getvalue())
    for key, value in ((_SHA_KEY, file_sha256(source)), ("dc2_source", source_name or source.name),
                       ("dc2_format", fmt)):
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    with atomic_file(out, overwrite=overwrite) as tmp:
        Path(tmp).write_bytes(proto.SerializeToString())
    return out
