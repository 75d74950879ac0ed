#!/usr/bin/env python
"""How well a scene's poses, depths and colours agree: the floor under any fit of its frames.

For pairs of training frames ``g`` frames apart (g = 1, 2, 4, ... in the few-view list), frame A's
depth is projected into frame B and compared with B's own depth (:func:`fastunc.geometry.depth_residuals`,
both directions).  On exact data the residuals are ~0 at every gap; real captures (7-Scenes poses come
from KinectFusion) drift apart with the gap, and a U-NeRF or a TSDF of those frames can agree with each
frame's depth only up to that spread.

Per frame, the registered depth's edges are also matched against the colour image's edges
(:func:`edge_alignment`): the pixel shift that brings the depth discontinuities onto the colour
(Canny) edges, and the median edge distance before and after it.  A shift shared by all frames is a
calibration error (e.g. of the colour principal point); one that varies from frame to frame is
colour/depth timing.  Either way a colour ray and the depth-supervised geometry behind it disagree.

    python scripts/depth_consistency.py --scene ../shared/data/7scenes-redkitchen --every 4 --downscale 2 \\
        [--pairs 12] [--json docs/bench/depth_consistency_redkitchen.json]

Writes Markdown tables to stdout (per gap: pairs, residual pixels, signed median, |r| median / p90, cm;
the edge alignment's median and spread of the best shift) and, with ``--json``, the numbers (per frame
too) plus the machine.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from fastunc.bench import machine_info
from fastunc.geometry import depth_residuals
from fastunc.io import atomic_write_json
from fastunc.scene import load_scene


def gap_pairs(n: int, gaps, per_gap: int) -> dict[int, list[tuple[int, int]]]:
    """Up to ``per_gap`` evenly spaced index pairs ``(i, i + g)`` of ``n`` frames for each gap ``g < n``."""
    out = {}
    for g in gaps:
        starts = np.arange(n - g)
        if starts.size:
            pick = np.unique(np.round(np.linspace(0, starts.size - 1, min(per_gap, starts.size))).astype(int))
            out[int(g)] = [(int(starts[k]), int(starts[k] + g)) for k in pick]
    return out


def consistency(frames, gaps=(1, 2, 4, 8, 16, 32, 64), per_gap: int = 12, max_px: float = 1.5,
                max_abs: float = 0.2, min_overlap: float = 0.05) -> list[dict]:
    """Per gap: the pooled residuals of its pairs (both directions) as ``pairs, pixels, signed_median_cm,
    abs_median_cm, abs_p90_cm``; pairs whose residuals cover less than ``min_overlap`` of A's pixels
    (little shared surface) are left out and counted in ``skipped``."""
    rows = []
    for g, pairs in gap_pairs(len(frames), gaps, per_gap).items():
        res, used, skipped = [], 0, 0
        for i, j in pairs:
            a, b = frames[i], frames[j]
            r = [depth_residuals(x.depth, x.K, x.c2w, y.depth, y.K, y.c2w, max_px=max_px, max_abs=max_abs)
                 for x, y in ((a, b), (b, a))]
            if min(len(r[0]), len(r[1])) < min_overlap * a.depth.size:
                skipped += 1
                continue
            res += r
            used += 1
        e = np.concatenate(res) if res else np.zeros(0)
        rows.append({"gap": g, "pairs": used, "skipped": skipped, "pixels": int(e.size),
                     **({"signed_median_cm": float(100 * np.median(e)), "abs_median_cm": float(100 * np.median(np.abs(e))),
                         "abs_p90_cm": float(100 * np.quantile(np.abs(e), 0.9))} if e.size else {})})
    return rows


def edge_alignment(rgb, depth, *, max_shift: int = 8, jump: float = 0.08) -> dict:
    """The integer shift ``(dx, dy)`` (px) that moves the depth image's discontinuities onto the colour edges.

    Depth edges: the nearer pixel of each pair of valid 4-neighbours whose depths differ by more than
    ``jump`` (m).  Colour edges: Canny (50, 150) of the grey image.  For every shift in
    ``[-max_shift, max_shift]²`` the score is the median distance (px) from the shifted depth edges to
    the nearest colour edge.

    Args:
        rgb: [H, W, 3] uint8; depth: [H, W] z-depth (m), 0 invalid, registered to ``rgb``.

    Returns:
        ``{"shift": [dx, dy], "dist_px": score at the best shift, "dist0_px": score unshifted,
        "edges": depth-edge pixels}``; with no depth edge, shift ``[0, 0]`` and NaN scores.
    """
    colour_edges = cv2.Canny(cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY), 50, 150) > 0
    dist = cv2.distanceTransform((~colour_edges).astype(np.uint8), cv2.DIST_L2, 3)
    d = np.asarray(depth, dtype=np.float32)
    v = d > 0
    near = np.zeros_like(v)
    for first, second in (((slice(None, -1),), (slice(1, None),)),  # vertical neighbours
                          ((slice(None), slice(None, -1)), (slice(None), slice(1, None)))):  # horizontal
        a, b = d[first], d[second]
        j = (np.abs(b - a) > jump) & v[first] & v[second]
        near[first] |= j & (a < b)
        near[second] |= j & (b < a)
    ys, xs = np.nonzero(near)
    if not xs.size:
        return {"shift": [0, 0], "dist_px": float("nan"), "dist0_px": float("nan"), "edges": 0}
    H, W = d.shape
    score = {}
    for dy in range(-max_shift, max_shift + 1):
        for dx in range(-max_shift, max_shift + 1):
            x, y = xs + dx, ys + dy
            ok = (x >= 0) & (x < W) & (y >= 0) & (y < H)
            score[(dx, dy)] = float(np.median(dist[y[ok], x[ok]])) if ok.any() else np.inf
    best = min(score, key=lambda k: (score[k], abs(k[0]) + abs(k[1])))  # ties: the smallest shift
    return {"shift": [int(best[0]), int(best[1])], "dist_px": score[best], "dist0_px": score[(0, 0)],
            "edges": int(xs.size)}


def alignment_summary(per_frame: list[dict]) -> dict:
    """Median and spread (median absolute deviation) of the per-frame best shifts, and the median edge
    distances unshifted / at each frame's best shift."""
    ok = [r for r in per_frame if r["edges"]]
    if not ok:
        return {"frames": 0}
    s = np.array([r["shift"] for r in ok], np.float64)
    med = np.median(s, axis=0)
    return {"frames": len(ok), "shift_median_px": med.tolist(), "shift_mad_px": np.median(np.abs(s - med), axis=0).tolist(),
            "dist0_median_px": float(np.median([r["dist0_px"] for r in ok])),
            "dist_best_median_px": float(np.median([r["dist_px"] for r in ok]))}


def table(rows: list[dict]) -> str:
    out = ["| gap (frames) | pairs | pixels | signed median (cm) | abs median (cm) | abs p90 (cm) |",
           "| ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        if r["pixels"]:
            out.append(f"| {r['gap']} | {r['pairs']} | {r['pixels']} | {r['signed_median_cm']:+.2f} | "
                       f"{r['abs_median_cm']:.2f} | {r['abs_p90_cm']:.2f} |")
        else:
            out.append(f"| {r['gap']} | 0 | 0 | — | — | — |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", required=True, help="scene folder")
    ap.add_argument("--split", default="train")
    ap.add_argument("--every", type=int, default=4, help="every K-th frame of the split (the few-view list)")
    ap.add_argument("--downscale", type=int, default=2)
    ap.add_argument("--pairs", type=int, default=12, help="pairs per gap (default 12)")
    ap.add_argument("--max-px", type=float, default=1.5,
                    help="forward-backward check: B's point must land this close to A's pixel (default 1.5)")
    ap.add_argument("--max-abs", type=float, default=0.2, help="residuals beyond this (m) are dropped (default 0.2)")
    ap.add_argument("--align-frames", type=int, default=16,
                    help="frames scored for colour/depth edge alignment, at full resolution (0 = skip; default 16)")
    ap.add_argument("--json", help="write the numbers here")
    args = ap.parse_args(argv)
    if args.every < 1 or args.downscale < 1 or args.pairs < 1 or args.max_abs <= 0 or args.max_px <= 0:
        ap.error("--every, --downscale and --pairs must be >= 1, --max-abs and --max-px > 0")
    if not Path(args.scene).exists():
        ap.error(f"--scene {args.scene}: not found")
    frames = load_scene(args.scene, downscale=args.downscale, split=args.split, every=args.every).frames
    if len(frames) < 2:
        ap.error(f"--scene {args.scene}: {len(frames)} frame(s) in split {args.split!r} every {args.every}; need 2")
    rows = consistency(frames, per_gap=args.pairs, max_px=args.max_px, max_abs=args.max_abs)
    print(f"{args.scene}: {len(frames)} frames ({args.split}, every {args.every}, downscale {args.downscale})\n")
    print(table(rows))
    align, summary = [], {"frames": 0}
    if args.align_frames > 0:
        names = [f.name for f in frames]
        pick = np.unique(np.round(np.linspace(0, len(names) - 1, min(args.align_frames, len(names)))).astype(int))
        full = load_scene(args.scene, names=[names[i] for i in pick]).frames  # edges at full resolution
        align = [{"frame": f.name, **edge_alignment(f.rgb, f.depth)} for f in full]
        summary = alignment_summary(align)
        if summary["frames"]:
            print(f"colour/depth edges over {summary['frames']} frames (full resolution): best shift median "
                  f"{summary['shift_median_px']} px (spread {summary['shift_mad_px']} px); median edge distance "
                  f"{summary['dist0_median_px']:.2f} px unshifted, {summary['dist_best_median_px']:.2f} px at each "
                  "frame's best shift")
    if args.json:
        atomic_write_json(args.json, {"scene": args.scene, "split": args.split, "every": args.every,
                                      "downscale": args.downscale, "max_px": args.max_px, "max_abs_m": args.max_abs,
                                      "rows": rows, "edge_alignment": {"summary": summary, "frames": align},
                                      "machine": machine_info()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
