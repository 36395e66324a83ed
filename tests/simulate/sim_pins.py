"""The pinned output of ``simulate_sweep(5, n_frames=6, height=48, width=64[, appearance=NAME])``.

The simulator renders with torch float32 operations whose last bits follow the CPU's kernels: the
same code gives other bytes on the project's Intel VM (where these tests were first pinned) and on
the AMD EPYC VM of 2026-12-23 (for some families only). So a sweep must match one of the known
exact digests, and on a CPU with neither it must match the recorded fingerprint (poses exactly;
per-frame mean and std within 0.05 grey levels, per-frame mask pixels within 2 %), which a change
of the simulator's code breaks as surely."""
import hashlib

import numpy as np


def digest(s):
    h = hashlib.sha256()
    for a in (s.frames, s.masks, np.round(s.poses, 9)):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def fingerprint(s) -> dict:
    return {"frame_mean": [float(f.mean()) for f in s.frames], "frame_std": [float(f.std()) for f in s.frames],
            "mask_px": [int(m.sum()) for m in s.masks],
            "poses": hashlib.sha256(np.round(s.poses, 6).tobytes()).hexdigest()[:16]}


#: exact digests by case: (Intel VM, AMD EPYC VM)
DIGESTS = {
    "default": {"648bf992f1dabd09", "e72f0fe1e6b8e12b"},
    "classic": {"648bf992f1dabd09", "e72f0fe1e6b8e12b"},
    "hypo": {"dfaac11c6db2b4ae", "a780770b38fa1b06"},
    "iso-no-capsule": {"7835ec5431d343d6", "7835ec5431d343d6"},
    "hyper": {"6aa5844819694b61", "bf8e540efcc2b10f"},
    "shadowed": {"cffe3a3972c44270", "9def7d261fcc5f76"},
    "soft-tz": {"cdda3018d29c8709", "09b198d4425b6763"},
    "coarse": {"50fa79d71341a292", "50fa79d71341a292"},
    "gain-tgc": {"6720062952a38c65", "6720062952a38c65"},
}
#: fingerprints recorded on the AMD EPYC VM
FINGERPRINTS = {
    "default": {"frame_mean": [18.645, 18.825, 18.658, 18.721, 18.356, 18.921], "frame_std": [27.417, 27.738, 27.418, 27.069, 26.72, 27.259], "mask_px": [279, 273, 273, 271, 271, 267], "poses": "8a062137922d9ff9"},
    "classic": {"frame_mean": [18.645, 18.825, 18.658, 18.721, 18.356, 18.921], "frame_std": [27.417, 27.738, 27.418, 27.069, 26.72, 27.259], "mask_px": [279, 273, 273, 271, 271, 267], "poses": "8a062137922d9ff9"},
    "hypo": {"frame_mean": [15.206, 15.342, 15.159, 15.271, 15.194, 15.632], "frame_std": [23.069, 23.377, 23.105, 22.85, 22.525, 23.021], "mask_px": [279, 273, 273, 271, 271, 267], "poses": "8a062137922d9ff9"},
    "iso-no-capsule": {"frame_mean": [16.248, 16.348, 16.168, 16.263, 16.105, 16.556], "frame_std": [24.236, 24.454, 24.191, 23.888, 23.547, 24.01], "mask_px": [279, 273, 273, 271, 271, 267], "poses": "8a062137922d9ff9"},
    "hyper": {"frame_mean": [18.959, 19.026, 18.853, 18.912, 18.641, 19.171], "frame_std": [27.863, 27.974, 27.829, 27.458, 27.295, 27.712], "mask_px": [279, 273, 273, 271, 271, 267], "poses": "8a062137922d9ff9"},
    "shadowed": {"frame_mean": [17.63, 18.032, 18.002, 18.588, 18.219, 18.73], "frame_std": [27.213, 27.769, 27.322, 27.056, 26.702, 27.117], "mask_px": [279, 273, 273, 271, 271, 267], "poses": "8a062137922d9ff9"},
    "soft-tz": {"frame_mean": [18.183, 18.325, 18.122, 18.168, 17.88, 18.395], "frame_std": [26.565, 26.84, 26.59, 26.212, 25.956, 26.315], "mask_px": [279, 273, 273, 271, 271, 267], "poses": "8a062137922d9ff9"},
    "coarse": {"frame_mean": [17.984, 18.433, 18.309, 17.899, 18.013, 18.53], "frame_std": [26.686, 27.043, 26.955, 26.401, 26.237, 27.017], "mask_px": [279, 273, 273, 271, 271, 267], "poses": "8a062137922d9ff9"},
    "gain-tgc": {"frame_mean": [5.355, 5.519, 5.349, 5.193, 5.148, 5.331], "frame_std": [12.517, 12.689, 12.278, 11.654, 11.588, 11.937], "mask_px": [279, 273, 273, 271, 271, 267], "poses": "8a062137922d9ff9"},
}


def matches(s, name: str) -> bool:
    """Whether sweep ``s`` is the pinned output of case ``name`` (module docstring)."""
    if digest(s) in DIGESTS[name]:
        return True
    got, want = fingerprint(s), FINGERPRINTS[name]
    return (got["poses"] == want["poses"] and len(got["mask_px"]) == len(want["mask_px"])
            and np.allclose(got["frame_mean"], want["frame_mean"], atol=0.05, rtol=0)
            and np.allclose(got["frame_std"], want["frame_std"], atol=0.05, rtol=0)
            and np.allclose(got["mask_px"], want["mask_px"], rtol=0.02, atol=1))
