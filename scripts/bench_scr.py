#!/usr/bin/env python
"""Benchmark E-SCRNet vs the SCRNet baseline, and confident vs all vs uncertain correspondences.

Trains both nets (same architecture and schedule; ``--minutes`` caps each run's wall-clock time),
then localizes the test split: SCRNet with all correspondences, E-SCRNet with all / confident
(``--keep``) / uncertain. Prints a table (paper Tables IV/V) and writes JSON; also a CDF plot of
all four variants. Peak memory is the process's max RSS.

    python scripts/bench_scr.py --scene ../shared/data/7scenes-redkitchen --minutes 20 \\
        --json bench/scr_redkitchen.json
    python scripts/bench_scr.py --demo --downscale 1 --minutes 5 --json bench/scr_demo.json
"""

from __future__ import annotations

import argparse
import json
import logging
import resource
import sys
import time
from pathlib import Path

from fastunc.localize import run_localize
from fastunc.localizer import LocalizeConfig, learning_curve_point
from fastunc.io import atomic_write_json, atomic_write_text
from fastunc.plots import plot_cdf
from fastunc.scr_data import load_frames
from fastunc.scr_predict import load_checkpoint
from fastunc.scr_train import TrainConfig, run_train

log = logging.getLogger("bench_scr")

DEFAULT_SCENE = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "7scenes-redkitchen"


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def text_table(results: dict) -> str:
    """The printed table: one row per (net, mode), then training times and peak memory."""
    hdr = (f"{'method':<22} {'acc 5cm/5°':>10} {'2cm/2°':>7} {'10cm/10°':>8} {'median cm, °':>14} "
           f"{'mean cm, °':>14} {'coord L1 m':>10} {'#corr':>6} {'RANSAC ms':>9} {'query ms':>8}")
    lines = [hdr, "-" * len(hdr)]
    for label, s in results["localize"].items():
        lines.append(f"{label:<22} {s['acc_5cm_5deg']:>10.1f} {s['acc_2cm_2deg']:>7.1f} {s['acc_10cm_10deg']:>8.1f} "
                     f"{s['median_t_cm']:>7.2f}, {s['median_r_deg']:<5.2f} {s['mean_t_cm']:>7.2f}, {s['mean_r_deg']:<5.2f} "
                     f"{s['mean_coord_l1_m']:>10.3f} {s['mean_correspondences']:>6.0f} {s['ransac_ms_mean']:>9.1f} "
                     f"{s['query_ms_mean']:>8.1f}")
    for loss, t in results["train"].items():
        lines.append(f"train {loss}: {t['seconds'] / 60:.1f} min, {t['steps']} steps, {t['n_views']} views")
    lines.append(f"peak RSS: {results['peak_rss_gb']:.2f} GB")
    return "\n".join(lines)


def markdown_table(results: dict) -> str:
    """The same results as a Markdown table (for docs/)."""
    rows = ["| method | % < 5 cm, 5° | % < 2 cm, 2° | % < 10 cm, 10° | median (cm, °) | mean (cm, °) "
            "| coord L1 (m) | corr. / query | RANSAC ms | query ms |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for label, s in results["localize"].items():
        rows.append(f"| {label} | {s['acc_5cm_5deg']:.1f} | {s['acc_2cm_2deg']:.1f} | {s['acc_10cm_10deg']:.1f} "
                    f"| {s['median_t_cm']:.1f}, {s['median_r_deg']:.2f} | {s['mean_t_cm']:.1f}, {s['mean_r_deg']:.2f} "
                    f"| {s['mean_coord_l1_m']:.3f} | {s['mean_correspondences']:.0f} | {s['ransac_ms_mean']:.1f} "
                    f"| {s['query_ms_mean']:.1f} |")
    return "\n".join(rows) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default=str(DEFAULT_SCENE), help="scene folder (default: RedKitchen)")
    ap.add_argument("--demo", action="store_true", help="use the default demo scene instead of --scene")
    ap.add_argument("--every", type=int, default=4, help="every K-th training frame")
    ap.add_argument("--downscale", type=int, default=2)
    ap.add_argument("--test-every", type=int, default=1, help="every K-th query frame")
    ap.add_argument("--minutes", type=float, default=20.0, help="training budget per net")
    ap.add_argument("--steps", type=int, default=6000, help="LR schedule length (cut by --minutes)")
    ap.add_argument("--lam", type=float, default=TrainConfig(scene="").lam)
    ap.add_argument("--keep", type=float, default=0.6)
    ap.add_argument("--losses", default="evidential,l1", help="comma list of evidential,l1")
    ap.add_argument("--work", default="bench/scr", help="folder for the runs")
    ap.add_argument("--json", default="", help="write results here")
    ap.add_argument("--md", default="", help="write the table as Markdown here")
    ap.add_argument("--from-json", default="", help="only print (and --md) the tables of an earlier --json")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reuse", action="store_true", help="skip training where WORK/<loss>/checkpoint.pt is final")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.from_json:
        results = json.loads(Path(args.from_json).read_text())
        print(text_table(results))
        if args.md:
            atomic_write_text(args.md, markdown_table(results))
        return 0

    scene = args.scene
    if args.demo:
        from fastunc.demo_scene import default_demo_scene

        scene = str(default_demo_scene())
    work = Path(args.work)
    results = {"scene": scene, "every": args.every, "downscale": args.downscale, "minutes": args.minutes,
               "keep": args.keep, "lam": args.lam, "train": {}, "localize": {}}
    queries = load_frames(scene, "test", args.test_every, args.downscale)
    curves = {}
    for loss in args.losses.split(","):
        run = work / loss
        cfg = TrainConfig(scene=scene, out=str(run), every=args.every, downscale=args.downscale, loss=loss,
                          lam=args.lam, steps=args.steps, minutes=args.minutes, threads=args.threads)
        t0 = time.perf_counter()
        if not (args.reuse and (run / "checkpoint.pt").exists()):
            run_train(cfg, curve_point=learning_curve_point)
        _, ck = load_checkpoint(run)
        results["train"][loss] = {"seconds": ck["train_seconds"], "wall_s": time.perf_counter() - t0,
                                  "steps": ck["step"], "n_views": ck["n_views"]}
        modes = ("all", "confident", "uncertain") if loss == "evidential" else ("all",)
        for mode in modes:
            lc = LocalizeConfig(run=str(run), scene=scene, out=str(run / f"localize-{mode}"), mode=mode,
                                keep=args.keep, every=args.test_every, threads=args.threads, calibrate=False)
            rep = run_localize(lc, frames=queries)
            label = f"{'E-SCRNet' if loss == 'evidential' else 'SCRNet'}, {mode}"
            results["localize"][label] = rep["summary"]
            curves[label] = rep.pop("curves")
    results["peak_rss_gb"] = _peak_rss_gb()
    plot_cdf(work / "cdf_all.png", curves)
    print(text_table(results))
    if args.json:
        atomic_write_json(args.json, results)
    if args.md:
        atomic_write_text(args.md, markdown_table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
