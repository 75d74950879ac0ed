#!/usr/bin/env python
"""Benchmark `fastunc fit` + `fastunc eval` against the U-NeRF targets (docs/BENCHMARKS.md).

    python scripts/bench_fit.py [--scene PATH] [--every K] [--downscale D] [--iters N]
                                [--ablations] [--torch-iters N] [--json PATH] [--out DIR]

Default scene: the demo scene. For ../shared/data/7scenes-redkitchen use
``--scene ../shared/data/7scenes-redkitchen --every 4 --downscale 2``.
Rows: the default fit; with --ablations also zeta = 0 (plain NLL, both terms) and
lambda_depth = 0; with --torch-iters N the same fit with the torch backend for N steps, to state
the end-to-end speed-up of the Taichi path (time per step). Each row reports held-out PSNR,
depth MAE, AUSE (colour/depth vs random), train seconds and peak RSS of its own process.
"""

import argparse
import resource
import sys
import time
from pathlib import Path

from fastunc.bench import in_fresh_process, machine_info, parse_overrides

TARGETS = {
    "demo": {"psnr": 32.0, "depth_mae_m": 0.015, "train_seconds": 180.0},  # issue 13
    "redkitchen": {"psnr": 22.0, "depth_mae_m": 0.05, "train_seconds": 600.0},
}


def _mean_last(history, key, n=4):
    vals = [h[key] for h in history[-n:] if key in h]
    return sum(vals) / len(vals) if vals else None


def _row(name, overrides, args):
    from fastunc.fit import FitConfig, fit
    from fastunc.nerf_eval import EvalConfig, evaluate

    cfg = FitConfig(scene=args.scene or "", out=str(Path(args.out) / name), iters=args.iters or FitConfig.iters,
                    every=args.every, downscale=args.downscale)
    for k, v in overrides.items():  # "field.hidden" / "march.step" reach the nested configs
        obj, _, attr = k.rpartition(".")
        setattr(getattr(cfg, obj) if obj else cfg, attr, v)
    t0 = time.perf_counter()
    summary = fit(cfg, progress=sys.stderr.isatty())
    wall = time.perf_counter() - t0
    res = {"name": name, "overrides": overrides, "iters": cfg.iters, "fit_wall_seconds": wall,
           "train_seconds": summary["train_seconds"], "seconds_per_step": summary["train_seconds"] / cfg.iters,
           "train_frames": summary["train_frames"], "image_hw": summary["image_hw"],
           # the last logged training batch, each frame through its own learned colour transform and pose
           # (mean of the last 4 logged batches: one batch of 4096 rays varies by ~0.3 dB)
           "train_psnr_batch": _mean_last(summary["history"], "psnr"),
           "train_depth_mae_batch_m": _mean_last(summary["history"], "depth_mae_m")}
    if overrides.get("backend") != "torch":
        ev = evaluate(EvalConfig(run=cfg.out, split="test", max_frames=args.eval_frames), progress=False)
        res.update({k: ev[k] for k in ("psnr", "psnr_neutral", "psnr_affine", "appearance", "depth_mae_m", "depth_rmse_m", "depth_median_m",
                                      "depth_p95_m", "median_depth_mae_m", "median_depth_p95_m", "ause_color",
                                      "ause_color_random",
                                      "ause_depth", "ause_depth_random", "spearman_color", "spearman_depth",
                                      "n_frames")})
    res["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    return res


def run_row(name, overrides, args):
    """Each row in its own process, so peak memory is that row's alone."""
    return in_fresh_process(_row, name, overrides, args)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=None, help="scene folder (default: demo scene)")
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--downscale", type=int, default=1)
    ap.add_argument("--iters", type=int, default=None, help="steps (default: FitConfig's)")
    ap.add_argument("--eval-frames", type=int, default=50)
    ap.add_argument("--ablations", action="store_true", help="also zeta=0 and lambda_depth=0 fits")
    ap.add_argument("--torch-iters", type=int, default=0, help="steps of the torch-backend fit (0: skip)")
    ap.add_argument("--row", action="append", default=[], metavar="NAME:KEY=VAL[,KEY=VAL]",
                    help="extra row with FitConfig overrides, e.g. zeta1:zeta=1.0 (repeatable)")
    ap.add_argument("--no-default", action="store_true", help="skip the default row (only --row rows)")
    ap.add_argument("--out", default="out/bench_fit", help="run folders")
    ap.add_argument("--json", help="write results as JSON")
    args = ap.parse_args(argv)
    kind = "redkitchen" if args.scene and "redkitchen" in str(args.scene) else "demo"
    specs = [parse_overrides(spec) for spec in args.row]  # a bad --row fails before any fit
    rows = [] if args.no_default else [run_row("default", {}, args)]
    for name, overrides in specs:
        rows.append(run_row(name, overrides, args))
    if args.ablations:
        rows.append(run_row("zeta0", {"zeta": 0.0, "zeta_depth": 0.0}, args))
        rows.append(run_row("lambda0", {"lambda_depth": 0.0}, args))
    if args.torch_iters:
        a = argparse.Namespace(**{**vars(args), "iters": args.torch_iters})
        rows.append(run_row("torch_backend", {"backend": "torch", "iters": args.torch_iters,
                                              "preview_every": 0}, a))
        if rows[0]["name"] == "default":
            rows[-1]["speedup_taichi_vs_torch_per_step"] = rows[-1]["seconds_per_step"] / rows[0]["seconds_per_step"]
    out = {"scene": args.scene or "demo", "kind": kind, "targets": TARGETS[kind], "machine": machine_info(),
           "rows": rows}
    hdr = "| row | iters | train s | s/step | train PSNR | PSNR (neutral · affine fit) | depth MAE cm | AUSE c (rand) | AUSE z (rand) | peak GB |"
    print(hdr)
    print("|---" * (hdr.count("|") - 1) + "|")
    for r in rows:
        if "psnr" in r:
            print(f"| {r['name']} | {r['iters']} | {r['train_seconds']:.0f} | {r['seconds_per_step']:.3f} | "
                  f"{r['train_psnr_batch'] or 0:.2f} | {r['psnr']:.2f} ({r['psnr_neutral']:.2f} · {r['psnr_affine']:.2f}) | {100 * r['depth_mae_m']:.2f} | {r['ause_color']:.3f} ({r['ause_color_random']:.3f}) | "
                  f"{r['ause_depth']:.3f} ({r['ause_depth_random']:.3f}) | {r['peak_rss_gb']:.2f} |")
        else:
            print(f"| {r['name']} | {r['iters']} | {r['train_seconds']:.0f} | {r['seconds_per_step']:.3f} | - | - | - | - | - | "
                  f"{r['peak_rss_gb']:.2f} |  (taichi is {r.get('speedup_taichi_vs_torch_per_step', 0):.1f}x faster per step)")
    if args.json:
        from fastunc.io import atomic_write_json

        atomic_write_json(args.json, out)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
