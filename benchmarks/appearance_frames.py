"""A contact sheet of the simulator's appearance families: one case per family, two frames each.

    python -m benchmarks.appearance_frames --out /tmp/families.png [--seed 3] [--height 240 --width 320]

Each tile pair: a frame a quarter of the way into the gland and one at its middle; the lower copy
carries the true mask's outline in green. What docs/simulator.md's family table describes.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np


def _tile(sweep, t):
    import cv2

    im = cv2.cvtColor(sweep.frames[t], cv2.COLOR_GRAY2BGR)
    outline = im.copy()
    cs, _ = cv2.findContours(sweep.masks[t].astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(outline, cs, -1, (0, 255, 0), 1)
    return np.concatenate([im, outline], 0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="PNG to write")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--width", type=int, default=320)
    args = ap.parse_args(argv)
    import cv2

    from dc2core.runtime import setup_torch
    from dc2core.simulate import simulate_sweep
    from dc2core.simulate.appearance import APPEARANCE_FAMILIES

    setup_torch()
    rows = []
    for name in APPEARANCE_FAMILIES:
        s = simulate_sweep(args.seed, n_frames=args.frames, height=args.height, width=args.width, appearance=name)
        has = np.flatnonzero(s.masks.reshape(s.n_frames, -1).any(1))
        pair = np.concatenate([_tile(s, has[len(has) // 4]), _tile(s, has[len(has) // 2])], 1)
        cv2.putText(pair, name, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(pair)
        print(name, s.meta["appearance"], flush=True)
    half = (len(rows) + 1) // 2
    left, right = np.concatenate(rows[:half], 0), np.concatenate(rows[half:], 0)
    if right.shape[0] < left.shape[0]:
        right = np.concatenate([right, np.zeros((left.shape[0] - right.shape[0], *right.shape[1:]), np.uint8)], 0)
    cv2.imwrite(args.out, np.concatenate([left, right], 1))
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
