#!/usr/bin/env python
"""Latency of the warm localization API: one full-resolution query image, net + RANSAC + pose uncertainty.

Loads a map once (``Localizer.load``; its pose calibration fitted or read from its cache beforehand,
not timed), then localizes ``--n`` query images of a scene split given as decoded arrays at the file's
own resolution (e.g. 640x480 for 7-Scenes; the image is scaled to the net's focal length inside the
call; decoding the file is not timed). Reports p50 / p95 / mean of the whole call and of its parts
(net forward, RANSAC, covariance and calibration). Writes JSON and prints a Markdown table.

    python scripts/bench_localize.py --map runs/rk4scr --scene ../shared/data/7scenes-redkitchen \\
        --n 100 --threads 2 --json docs/bench/localize_latency.json
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

import numpy as np

from fastunc.bench import machine_info
from fastunc.io import atomic_write_json
from fastunc.localizer import Localizer
from fastunc.scene import evenly_spaced, load_scene, split_names


def _stats(xs_ms) -> dict:
    xs = np.asarray(xs_ms, np.float64)
    return {"p50": float(np.percentile(xs, 50)), "p95": float(np.percentile(xs, 95)), "mean": float(xs.mean())}


def run(args) -> dict:
    loc = Localizer.load(args.map, rgbd=args.rgbd, threads=args.threads, calibrate=not args.no_calibration)
    names = split_names(args.scene, args.split)
    names = [names[i] for i in evenly_spaced(len(names), args.n + args.warmup)]
    frames = load_scene(args.scene, names=names).frames  # full resolution, as stored
    H, W = frames[0].hw
    parts = {"total": [], "net": [], "ransac": [], "uncertainty": []}
    for i, fr in enumerate(frames):
        depth = fr.depth if args.rgbd else None
        t0 = time.perf_counter()
        img, K, d = loc.prepare(fr.rgb, depth, fr.K)
        rec = loc.record(img, K, d, name=fr.name)
        total = time.perf_counter() - t0
        if i < args.warmup:
            continue
        parts["total"].append(1e3 * total)
        parts["net"].append(1e3 * rec["net_s"])
        parts["ransac"].append(1e3 * rec["ransac_s"])
        parts["uncertainty"].append(1e3 * rec["unc_s"])
    return {"machine": machine_info(), "map": str(args.map), "scene": str(args.scene), "split": args.split,
            "queries": len(parts["total"]), "image_hw": [H, W], "net_input_hw": list(loc.camera[1]),
            "threads": args.threads, "solver": loc.cfg.solver, "calibrated": loc.calibration.calibrated,
            "ms": {k: _stats(v) for k, v in parts.items()}}


def table(res: dict) -> str:
    m = res["machine"]
    lines = [f"machine: {m['cpu']}, {res['threads']} threads; {res['queries']} queries of {res['image_hw'][1]}x"
             f"{res['image_hw'][0]} (net input {res['net_input_hw'][1]}x{res['net_input_hw'][0]}), solver {res['solver']}",
             "", "| part | p50 (ms) | p95 (ms) | mean (ms) |", "| --- | ---: | ---: | ---: |"]
    lines += [f"| {k} | {v['p50']:.1f} | {v['p95']:.1f} | {v['mean']:.1f} |" for k, v in res["ms"].items()]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--map", required=True, help="SCR run or pipeline folder")
    p.add_argument("--scene", required=True, help="scene whose split frames are the queries")
    p.add_argument("--split", default="test")
    p.add_argument("--n", type=int, default=100, help="timed queries")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rgbd", action="store_true")
    p.add_argument("--no-calibration", action="store_true")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    res = run(args)
    print(table(res))
    if args.json:
        atomic_write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
