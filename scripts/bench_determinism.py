#!/usr/bin/env python
"""Deterministic mode of `fastunc fit`: its cost per step and the default mode's run-to-run spread.

    python scripts/bench_determinism.py [--iters 120] [--runs 3] [--scene PATH] [--eval-frames 10]
                                        [--json docs/bench/fit_determinism_demo.json] [--out DIR]

Fits the same config and seed ``--runs`` times in the default mode and twice in deterministic mode
(``FitConfig.deterministic``; :mod:`fastunc.determinism`), interleaved (default, deterministic,
default, ...).  The cost is measured apart, in one more fit that flips the mode after every step
(medians of the two modes' step times): on a shared host whose load changes by 2x between runs,
only that pairing compares the modes.  Per run: seconds per
step, held-out PSNR and depth MAE (``fastunc eval``, ``--eval-frames`` test frames); per mode: the
spread (max - min) of those and the largest relative parameter difference between its runs
(``max |a - b| / max |a|`` per tensor, the hash table and the MLP weights apart).  Every run is a
fresh process (Taichi and torch start cold the same way each time).  Threads: ``$FASTUNC_THREADS``
or the available cores, recorded in the JSON.  Writes a JSON and prints a table.
"""

import argparse
import json
import sys
import time
from pathlib import Path

from fastunc.bench import in_fresh_process, machine_info
from fastunc.io import atomic_write_json


def _run(name, deterministic, args):
    from fastunc.fit import FitConfig, fit
    from fastunc.nerf_eval import EvalConfig, evaluate

    cfg = FitConfig(scene=args.scene or "", out=str(Path(args.out) / name), iters=args.iters, seed=0,
                    ckpt_every=max(1, args.iters // 3), deterministic=deterministic)
    t0 = time.perf_counter()
    summary = fit(cfg, progress=False)
    wall = time.perf_counter() - t0
    ev = evaluate(EvalConfig(run=cfg.out, split="test", max_frames=args.eval_frames), progress=False)
    return {"name": name, "deterministic": deterministic, "iters": cfg.iters, "fit_wall_seconds": wall,
           "seconds_per_step": summary["train_seconds"] / cfg.iters, "psnr": ev["psnr"],
           "depth_mae_m": ev["depth_mae_m"], "out": cfg.out}


def _paired_steps(args):
    """Seconds per step of the two modes measured in one fit, alternating step by step (the mode is torch's
    process-wide switch, flipped after every step): a change of the host's load falls on both alike."""
    import statistics

    import torch

    from fastunc.fit import FitConfig, fit

    cfg = FitConfig(scene=args.scene or "", out=str(Path(args.out) / "paired"), iters=args.iters, seed=0,
                    ckpt_every=args.iters, deterministic=False)
    times, state = {False: [], True: []}, {"mode": False, "last": None}

    def on_step(it, stats):
        now = time.perf_counter()
        if state["last"] is not None and it > args.warmup:
            times[state["mode"]].append(now - state["last"])
        state["mode"] = not state["mode"]
        torch.use_deterministic_algorithms(state["mode"])
        state["last"] = time.perf_counter()

    fit(cfg, progress=False, on_step=on_step)
    torch.use_deterministic_algorithms(False)
    med = {m: statistics.median(v) for m, v in times.items()}
    return {"steps_per_mode": len(times[True]), "median_s_per_step": {"default": med[False], "deterministic": med[True]},
            "mean_s_per_step": {"default": statistics.fmean(times[False]), "deterministic": statistics.fmean(times[True])},
            "ratio_median": med[True] / med[False]}


def _params(run):
    import torch

    ck = torch.load(Path(run) / "checkpoint.pt", weights_only=False, map_location="cpu")
    out = {f"model.{k}": v for k, v in ck["model"].items() if v.dtype.is_floating_point}
    for grp in ("appearance", "poses"):
        out.update({f"{grp}.{k}": v for k, v in ck.get(grp, {}).items()})
    return out


def max_rel_diff(run_a, run_b) -> dict:
    """Largest ``max |a - b| / max |a|`` over the hash table, over the MLP weights and over the rest."""
    a, b = _params(run_a), _params(run_b)
    groups = {"table": 0.0, "mlp": 0.0, "frames": 0.0}
    for k, va in a.items():
        vb = b[k]
        scale = float(va.abs().max()) or 1.0
        d = float((va - vb).abs().max()) / scale
        g = "table" if k == "model.table" else "mlp" if k.startswith("model.") else "frames"
        groups[g] = max(groups[g], d)
    return groups


def _spread(rows, key):
    vals = [r[key] for r in rows]
    return max(vals) - min(vals)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="", help="scene folder (default: the demo scene)")
    ap.add_argument("--iters", type=int, default=120)
    ap.add_argument("--runs", type=int, default=3, help="default-mode runs (deterministic mode: 2)")
    ap.add_argument("--eval-frames", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=10, help="steps left out of the paired timing")
    ap.add_argument("--paired-only", action="store_true", help="only the step-by-step paired timing")
    ap.add_argument("--out", default="runs/bench_determinism")
    ap.add_argument("--json", default="docs/bench/fit_determinism_demo.json")
    args = ap.parse_args(argv)
    import os

    if os.environ.get("FASTUNC_DETERMINISTIC"):
        ap.error("unset FASTUNC_DETERMINISTIC: it would force one mode on every run")
    paired = in_fresh_process(_paired_steps, args)
    print(f"paired steps: default {paired['median_s_per_step']['default']:.3f} s, deterministic "
          f"{paired['median_s_per_step']['deterministic']:.3f} s (median of {paired['steps_per_mode']} each)",
          file=sys.stderr)
    if args.paired_only:
        report = {"machine": machine_info(), "iters": args.iters, "warmup": args.warmup, "scene": args.scene or "demo",
                  "paired_steps": paired, "command": "python scripts/bench_determinism.py " + " ".join(argv or sys.argv[1:])}
        atomic_write_json(args.json, report)
        print(json.dumps(paired, indent=2))
        return 0
    plan = []
    for i in range(max(args.runs, 2)):
        if i < args.runs:
            plan.append((f"default-{i}", False))
        if i < 2:
            plan.append((f"deterministic-{i}", True))
    rows = []
    for name, det in plan:
        rows.append(in_fresh_process(_run, name, det, args))
        r = rows[-1]
        print(f"{name:16s} {r['seconds_per_step']:.3f} s/step  PSNR {r['psnr']:.3f} dB  depth MAE "
              f"{100 * r['depth_mae_m']:.3f} cm", file=sys.stderr)
    modes = {}
    for det in (False, True):
        rs = [r for r in rows if r["deterministic"] == det]
        diffs = [max_rel_diff(rs[0]["out"], r["out"]) for r in rs[1:]]
        modes["deterministic" if det else "default"] = {
            "runs": len(rs),
            "seconds_per_step_mean": sum(r["seconds_per_step"] for r in rs) / len(rs),
            "psnr_spread_db": _spread(rs, "psnr"), "depth_mae_spread_m": _spread(rs, "depth_mae_m"),
            "max_rel_param_diff": {g: max(d[g] for d in diffs) for g in diffs[0]},
            "bit_identical": all(v == 0.0 for d in diffs for v in d.values()),
        }
    cost = paired["ratio_median"]
    report = {"machine": machine_info(), "iters": args.iters, "scene": args.scene or "demo", "rows": rows,
              "modes": modes, "paired_steps": paired, "deterministic_cost_ratio": cost,
              "command": "python scripts/bench_determinism.py " + " ".join(argv or sys.argv[1:])}
    atomic_write_json(args.json, report)
    print("| mode | runs | s/step | PSNR spread (dB) | depth MAE spread (cm) | max rel. diff table / MLP | bit-identical |")
    print("|---|---|---|---|---|---|---|")
    for m, v in modes.items():
        d = v["max_rel_param_diff"]
        print(f"| {m} | {v['runs']} | {v['seconds_per_step_mean']:.3f} | {v['psnr_spread_db']:.3f} | "
              f"{100 * v['depth_mae_spread_m']:.3f} | {d['table']:.1e} / {d['mlp']:.1e} | {v['bit_identical']} |")
    print(f"deterministic / default time per step (paired steps, median): {cost:.3f}  -> {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
