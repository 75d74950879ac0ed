#!/usr/bin/env python
"""Geometry for rendered views: the TSDF of the real training depth, ray-cast at held-out poses,
against the held-out frames' real depth (and, with ``--fit RUN``, U-NeRF's render depth beside it).

    python scripts/bench_tsdf.py --scene ../shared/data/7scenes-redkitchen --downscale 2 --every 4 \\
        [--fit runs/fit-redkitchen] [--json out/bench_tsdf.json]

Writes a Markdown table to stdout and the numbers to ``--json``: fuse time, ray-cast time per view,
coverage (share of valid real-depth pixels with a TSDF surface) and absolute z-depth error (MAE,
median, p95) over the covered pixels.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from fastunc.bench import machine_info
from fastunc.scene import load_scene
from fastunc.tsdf import fuse_tsdf


def _stats(errs: list[np.ndarray], cover: list[float]) -> dict:
    e = np.concatenate(errs) if errs else np.zeros(0)
    return {"coverage": float(np.mean(cover)), "mae_cm": float(100 * e.mean()), "median_cm": float(100 * np.median(e)),
            "p95_cm": float(100 * np.percentile(e, 95))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", required=True)
    ap.add_argument("--downscale", type=int, default=2)
    ap.add_argument("--every", type=int, default=4, help="every K-th training frame is fused")
    ap.add_argument("--test-every", type=int, default=10, help="every K-th test frame is scored")
    ap.add_argument("--voxel", type=float, default=0.0, help="0: the fuse_tsdf default")
    ap.add_argument("--fit", help="a U-NeRF run of the same frames: score its render depth too")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    train = load_scene(args.scene, downscale=args.downscale, split="train", every=args.every).frames
    test = load_scene(args.scene, downscale=args.downscale, split="test", every=args.test_every).frames
    t = time.perf_counter()
    vol = fuse_tsdf(train, voxel=args.voxel, progress=True)
    fuse_s = time.perf_counter() - t
    rows = {"tsdf": ([], [])}
    model = None
    if args.fit:
        from fastunc.fit import load_run

        model = load_run(args.fit)  # (model, grid, config, checkpoint)
        rows["U-NeRF render"] = ([], [])
    t = time.perf_counter()
    for f in test:
        z = vol.raycast(f.K, f.c2w, *f.depth.shape)
        for name, zz in (("tsdf", z),) + ((("U-NeRF render", _render_depth(model, f)),) if model else ()):
            m = (zz > 0) & (f.depth > 0)
            rows[name][1].append(float(m.sum() / max(1, (f.depth > 0).sum())))
            rows[name][0].append(np.abs(zz[m] - f.depth[m]))
    per_view = (time.perf_counter() - t) / len(test)
    res = {"machine": machine_info(), "scene": args.scene, "downscale": args.downscale, "train_frames": len(train),
           "test_frames": len(test), "voxel_m": vol.voxel, "trunc_m": vol.trunc, "volume": list(vol.shape),
           "fuse_s": fuse_s, "seconds_per_test_view": per_view,
           "rows": {k: _stats(*v) for k, v in rows.items()}}
    print(f"{res['machine']['cpu']}: fused {len(train)} frames into {vol.shape} voxels of {vol.voxel:.4f} m in "
          f"{fuse_s:.1f} s; {per_view:.2f} s per test view\n")
    print("| depth of held-out views | coverage | MAE (cm) | median (cm) | p95 (cm) |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for k, s in res["rows"].items():
        print(f"| {k} | {100 * s['coverage']:.1f} % | {s['mae_cm']:.2f} | {s['median_cm']:.2f} | {s['p95_cm']:.2f} |")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


def _render_depth(run, frame) -> np.ndarray:
    """U-NeRF's rendered z-depth of ``frame``'s pose (the march settings the run trained with)."""
    from fastunc.unerf import render_image

    model, grid, cfg, _ = run
    return render_image(model, grid, cfg.march, frame.K, frame.c2w, *frame.depth.shape)["depth"]


if __name__ == "__main__":
    raise SystemExit(main())
