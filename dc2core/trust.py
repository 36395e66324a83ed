"""A reconstruction's trust verdict: ``ok`` or ``doubtful``, with the reasons.

One place decides (so the CLI, ``dc2 batch``'s manifest and the Slicer module agree); the
thresholds are constants here, documented in docs/outputs.md. ``doubtful`` means "check before
fusing with MRI", not "wrong": each reason names what to check.
"""
from __future__ import annotations

__all__ = ["verdict", "outside_range", "RANGE_MARGINS", "VOLUME_RANGE_CC", "MAX_DRIFT_P90_MM",
           "MAX_DRIFT_P90_FRACTION", "MIN_SEG_MARGIN", "MIN_GLAND_FRAMES", "MAX_END_AREA_RATIO",
           "MAX_FIELD_EDGE_FRACTION", "PARTIAL_COVERAGE", "TILT_SCALE_WARNING", "IMPLAUSIBLE_SPACING_WARNING", "coverage_reasons"]

#: A value counts as outside a training (or calibration) range [lo, hi] below ``RANGE_MARGINS[0] * lo``
#: or above ``RANGE_MARGINS[1] * hi``: the motion networks' input checks, the speckle-net's pixel
#: check and a drift band's pixel-size check all use it.
RANGE_MARGINS = (0.8, 1.25)


def outside_range(values, lo: float, hi: float) -> bool:
    """Whether any of ``values`` lies outside ``[lo, hi]`` widened by :data:`RANGE_MARGINS`."""
    vals = [float(v) for v in values]
    return min(vals) < RANGE_MARGINS[0] * float(lo) or max(vals) > RANGE_MARGINS[1] * float(hi)

#: A prostate volume outside this range (cc) is implausible (adult glands: about 10-150 cc).
VOLUME_RANGE_CC = (5.0, 250.0)
#: The drift band is wide when its p90 passes this many mm ...
MAX_DRIFT_P90_MM = 10.0
#: ... or this fraction of the sweep length.
MAX_DRIFT_P90_FRACTION = 0.35
#: The segmentation is hesitant when its mean margin |2p - 1| inside the gland is below this ...
#: (0.69: chosen for the fourth bundled segmentation model on the even-index patients of 110 simulated
#: sweeps of eight appearance families and a second probe, `python -m benchmarks.segmentation_families
#: --records FAMILIES.json WIDE.json`; on the odd-index half it flags the 5 sweeps with 3D Dice < 0.7
#: and none of the 50 others; 2 of the 102 good sweeps are flagged in all: docs/segmentation.md,
#: "Appearance families". The third model's value was 0.67: retune when the model changes. Kept for
#: the fifth model, which has one sweep below 0.7 of the 110 (margin 0.74, not flagged) and none to
#: tune on in the even half; its good sweeps' margins start at 0.78)
MIN_SEG_MARGIN = 0.69
#: ... or when fewer than this fraction of frames show a gland (kept at 0.1 by the same measurement:
#: the fraction follows the sweep's coverage of the gland, 0.57-1.0 of the frames there, more than
#: the network's failures).
MIN_GLAND_FRAMES = 0.1
#: The sweep did not image the whole gland (report.json's ``segmentation.coverage``) when the gland's
#: cross-section at the sweep's first or last frames passes this ratio of its largest: for an
#: ellipsoidal gland, 10 % of its volume or more lies beyond that end
#: (``dc2core.segmentation.confidence.cap_fraction(0.63)`` = 0.10). Set from that geometry, before
#: any measurement; docs/segmentation.md "Coverage" measures it.
MAX_END_AREA_RATIO = 0.63
#: ... or when this share of the gland's outline lies on the imaging field's edge: a round section
#: cut by a straight edge has 24 % of its outline on the cut when 10 % of its area is cut off.
MAX_FIELD_EDGE_FRACTION = 0.24
#: The warning of :func:`dc2core.pipeline.with_sweep_angle` when a given angle scales the estimated
#: tilt by more than 1.5x either way: the drift band for a given angle assumes it is right (to about
#: 2 degrees), so such a sweep is doubtful.
TILT_SCALE_WARNING = "scales the estimated tilt by"
#: The warning of a Sweep given in Python whose spacing makes the imaging depth implausible
#: (:data:`dc2core.io.plus.PLAUSIBLE_DEPTH_MM`; files with such a spacing are refused as a placeholder).
IMPLAUSIBLE_SPACING_WARNING = "check that spacing= is in millimetres per pixel"
#: Every coverage reason contains this phrase (the benchmarks tell them apart by it).
PARTIAL_COVERAGE = "may not have imaged the whole gland"


def verdict(report: dict) -> dict:
    """``{"verdict": "ok" | "doubtful", "reasons": [...]}`` from a ``report.json`` dict."""
    reasons = []
    for w in report.get("warnings", []):
        if "outside the training range" in w:
            reasons.append(f"input outside the motion model's training ranges ({w})")
        elif TILT_SCALE_WARNING in w:  # a given sweep angle far from the images' (a wrong angle, or no tilt)
            reasons.append(f"the given sweep angle and the images disagree ({w})")
        elif IMPLAUSIBLE_SPACING_WARNING in w:  # a Sweep's spacing in the wrong unit: every mm is off
            reasons.append(f"implausible pixel size ({w})")
    if report.get("trajectory") == "estimated":
        unc = report.get("uncertainty")
        if not unc:
            reasons.append("no calibrated drift band for this motion estimator (see docs/uncertainty.md)")
        else:
            if unc.get("geometry_note"):
                reasons.append(unc["geometry_note"])
            p90, length = unc["final_drift_mm_p90"], report.get("sweep_length_mm") or 0.0
            if p90 > MAX_DRIFT_P90_MM or (length > 0 and p90 > MAX_DRIFT_P90_FRACTION * length):
                reasons.append(f"wide drift band: the last frame may be {p90:.1f} mm off (p90) over a "
                               f"{length:.1f} mm sweep")
    seg = report.get("segmentation") or {}
    conf = seg.get("confidence")
    found = True
    if conf:
        if conf["margin"] is None or conf["frames_with_gland_fraction"] < MIN_GLAND_FRAMES:
            found = False
            reasons.append(f"the segmentation found a gland in only {100 * conf['frames_with_gland_fraction']:.0f} % "
                           "of the frames")
        elif conf["margin"] < MIN_SEG_MARGIN:
            reasons.append(f"low segmentation confidence (margin {conf['margin']:.2f} < {MIN_SEG_MARGIN})")
    if found:  # where the network found (almost) no gland, what it found says nothing of the coverage
        reasons += coverage_reasons(seg.get("coverage"))
    cc = report.get("prostate_volume_cc")
    if cc is not None and not VOLUME_RANGE_CC[0] <= cc <= VOLUME_RANGE_CC[1]:
        reasons.append(f"implausible prostate volume {cc:.1f} cc (expected {VOLUME_RANGE_CC[0]:g}-"
                       f"{VOLUME_RANGE_CC[1]:g} cc)")
    return {"verdict": "doubtful" if reasons else "ok", "reasons": reasons}


def coverage_reasons(cov: dict | None) -> list[str]:
    """The reasons of report.json's ``segmentation.coverage`` (see :data:`MAX_END_AREA_RATIO`)."""
    if not cov:
        return []
    out = []
    ends = cov.get("end_area_ratio")
    if ends:
        cut = [name for name, r in zip(("first", "last"), ends) if r > MAX_END_AREA_RATIO]
        if cut:
            r = max(ends)
            out.append(f"the sweep {PARTIAL_COVERAGE}: the gland is still {100 * r:.0f} % of its largest "
                       f"cross-section in the sweep's {' and '.join(cut)} frames, so the volume is a lower bound")
    edge = cov.get("field_edge_fraction")
    if edge is not None and edge > MAX_FIELD_EDGE_FRACTION:
        out.append(f"the sweep {PARTIAL_COVERAGE}: {100 * edge:.0f} % of the gland's outline lies on the "
                   "imaging field's edge, so part of it may be outside the image and the volume is a lower bound")
    return out
