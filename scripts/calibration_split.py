#!/usr/bin/env python
"""What the pose calibration can do when its calibration queries are drawn like the test queries.

An analysis, never a way to calibrate a map: it takes a ``fastunc localize`` report with ground truth
(its per-query raw measures and errors), fits the calibration on every other query (even indices) and
scores the rest (odd), then the other way round, for each confidence lever; beside it, the report's own
calibration (fitted on the map's calibration queries). The gap between the two is what the mismatch
between calibration and test queries costs (docs/RESULTS.md, "How far to trust a pose").

    python scripts/calibration_split.py docs/bench/localize_uncertainty_redkitchen_ds4_pnp_2026-12-22.json \\
        --json docs/bench/calibration_split_redkitchen_ds4_pnp_2026-12-22.json
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from fastunc.io import atomic_write_json, read_json
from fastunc.pose_calibration import LEVERS, bound_coverage, fit_calibration, uncertainty_report


def split_half(frames: list[dict], lever: str) -> dict:
    """Mean over the two halves of AUROC, precision at 50 % and bound coverage (fit on one half, score the other)."""
    rows = []
    for a, b in ((frames[0::2], frames[1::2]), (frames[1::2], frames[0::2])):
        cal = fit_calibration(a, lever, quiet=True)
        scored = [{**r, "confidence": cal.confidence(r), **(cal.radii(r) if r["ok"] and math.isfinite(r["t68_raw_m"])
                                                          else {})} for r in b]
        u = uncertainty_report(scored, cal, a)
        rows.append({"auroc": u["auroc"], "precision_50": u["precision_at"]["50"], **bound_coverage(b, cal)})
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("report", help="a fastunc localize report.json with ground truth")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    rep = read_json(args.report)
    frames = rep["frames"]
    out = {"report": args.report, "n_queries": len(frames), "levers": {}}
    for lever in LEVERS:
        try:
            out["levers"][lever] = split_half(frames, lever)
        except ValueError:  # a lever whose measure the report lacks (spread without re-runs)
            continue
    u = rep["uncertainty"]
    out["own_calibration"] = {"bounds": u["bounds"], "levers": {k: v["auroc"] for k, v in u["levers"].items()}}
    print(f"{args.report}: {len(frames)} queries; calibrated on half of them, scored on the other half")
    print("| lever | AUROC | precision at 50 % | in t68 | in t95 | in r68 | in r95 |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for k, v in out["levers"].items():
        print(f"| {k} | {v['auroc']:.3f} | {v['precision_50']:.1f} % | {v['t68']:.1f} | {v['t95']:.1f} | {v['r68']:.1f} | "
              f"{v['r95']:.1f} |")
    b = u["bounds"]
    print(f"own calibration (the map's calibration queries): in t68 / t95 {b['t68']:.1f} / {b['t95']:.1f}, "
          f"r68 / r95 {b['r68']:.1f} / {b['r95']:.1f}")
    if args.json:
        atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
