#!/usr/bin/env python
"""The method's own comparison, with seeds: finetune one base E-SCRNet on real ∪ selected U-NeRF views
("views") and, for the same steps and schedule, on the real frames alone ("control").

Given a base net (``fastunc scr train``, trained on the real frames) and a render folder
(``fastunc render``) of the same scene, this

1. selects ``k`` views by the base net's epistemic uncertainty (``fastunc select``, high policy, the
   pipeline's pruning): ``OUT/selection.json``;
2. localizes the test split with the base net (the reference of the plateau check);
3. for each seed 0 .. N−1 finetunes the base twice with the same seed, steps and learning rate (the
   pipeline's finetuning: no L1 warm-up): ``OUT/arms/control-sN`` and ``OUT/arms/views-sN``, and
   localizes the test split with each (confident 60 % of the correspondences, RANSAC-PnP);
4. writes ``OUT/results.json`` (per-seed summaries, mean ± std, the per-seed differences views −
   control) and ``OUT/results.md``, and the arms' learning curves (``OUT/curves-median.png``,
   ``OUT/curves-l1.png``).

The plateau check is the control's move of the median from the base: near 0 means the control's extra
steps do not help on their own, so a difference between the arms is the views' doing.  Every unit is
skipped when its outputs exist (training resumes from its checkpoint), so an interrupted run resumes.

    python scripts/views_vs_control.py --base runs/rk4/base --render runs/rk4/render \\
        --out runs/rk4/vvc --seeds 3 --steps 1000 --lr 5e-4 -k 100
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path

import numpy as np

from fastunc.io import atomic_write_json, atomic_write_text, read_json
from fastunc.localizer import LocalizeConfig, summarize_errors
from fastunc.plots import COLORS
from fastunc.scr_predict import load_checkpoint
from fastunc.scr_train import TrainConfig, plot_curves, read_curve
from fastunc.select import SelectConfig, run_select

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reproduce_tables import aggregate, localize_once, paired_differences, train_once  # noqa: E402  (the tables' units, shared)

ARMS = ("control", "views")
#: (summary key, label, digits, better when lower)
SHOWN = (("median_t_cm", "median (cm)", 2, True), ("median_r_deg", "median (°)", 2, True),
         ("acc_5cm_5deg", "% < 5 cm, 5°", 1, False), ("acc_10cm_10deg", "% < 10 cm, 10°", 1, False),
         ("mean_coord_l1_m", "coord L1 (m)", 3, True))


ARM_COLOURS = {"control": COLORS[0], "views": COLORS[1]}  # one colour per arm
SEED_LINES = ("-", "--", ":", "-.")  # one line style per seed


def curve_styles(curves: dict) -> dict[str, dict]:
    """Line keywords for labels ``"ARM, seed N"``: the arm gives the colour, the seed the line style."""
    styles = {}
    for label in curves:
        arm, _, seed = label.partition(", seed ")
        styles[label] = {"color": ARM_COLOURS.get(arm, "0.4"), "linestyle": SEED_LINES[int(seed or 0) % len(SEED_LINES)]}
    return styles


VIEWS_INFO = ("view_geometry", "real_fraction", "max_color_var", "view_color_tol")  # the views arm's settings, recorded in results


def _say(msg: str) -> None:
    print(f"[views-vs-control] {msg}", file=sys.stderr, flush=True)


def arm_config(base: str, base_tc: dict, arm: str, seed: int, steps: int, lr: float, selection: Path,
               out: Path, threads: int, views: dict | None = None) -> TrainConfig:
    """The finetuning of ``base`` for one arm and seed: the base's own settings (scene, frames,
    downscale, loss, augmentation, pixel thresholds) with the pipeline's finetuning changes.
    ``views`` changes TrainConfig fields of the views arm only (e.g. ``view_geometry``,
    ``real_fraction``, ``max_color_var``); fields missing or None keep the base's."""
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    tc = TrainConfig(**{k: v for k, v in base_tc.items() if k in names})
    tc = dataclasses.replace(tc, out=str(out), init=str(base), extra=[str(selection)] if arm == "views" else [],
                             steps=steps, restart=0.0, lr=lr, l1_warmup=0.0, seed=seed, threads=threads, resume=False, minutes=0.0)
    changes = {k: v for k, v in (views or {}).items() if v is not None} if arm == "views" else {}
    unknown = set(changes) - names
    if unknown:
        raise ValueError(f"views arm: not TrainConfig fields: {sorted(unknown)}")
    return dataclasses.replace(tc, **changes)


def summarize(base: dict, arms: dict[str, list[dict]]) -> dict:
    """Means ± std per arm and the per-seed differences views − control (seeds paired by index)."""
    agg = {arm: aggregate(v) for arm, v in arms.items() if v}
    diff = paired_differences(arms.get("views", []), arms.get("control", []), [key for key, *_ in SHOWN])
    plateau = np.array([c["median_t_cm"] - base["median_t_cm"] for c in arms.get("control", [])], np.float64)
    return {"aggregate": agg, "views_minus_control": diff,
            "plateau_check_cm": {"per_seed": plateau.tolist(),
                                 "mean": float(plateau.mean()) if plateau.size else float("nan")}}


def segments(frames: dict[str, list[list[dict]]], n_segments: int) -> list[dict]:
    """Where along the query sequence each arm wins: the queries (in their split's order) cut into
    ``n_segments`` contiguous runs, each arm's accuracy, median and coordinate L1 per run, mean over seeds.

    ``frames[arm][seed]`` is a localize report's ``frames`` list (``name``, ``t_err_m``, ``r_err_deg``,
    ``coord_l1_m`` per query); every seed of every arm must hold the same queries in the same order.
    Returns one dict per segment: ``first`` / ``last`` query name, ``n``, and per arm ``acc_5cm_5deg`` (%),
    ``median_t_cm`` and ``mean_coord_l1_m``.
    """
    runs = [r for arm in ARMS for r in frames.get(arm, [])]
    if not runs:
        return []
    names = [f["name"] for f in runs[0]]
    if any([f["name"] for f in r] != names for r in runs):
        raise ValueError("segments: the arms' localize reports hold different queries")
    cuts = np.array_split(np.arange(len(names)), min(n_segments, len(names)))
    out = []
    for idx in cuts:
        seg = {"first": names[idx[0]], "last": names[idx[-1]], "n": len(idx)}
        for arm in ARMS:
            per_seed = []
            for r in frames.get(arm, []):
                sub = [r[i] for i in idx]
                s = summarize_errors(np.array([f["t_err_m"] for f in sub]), np.array([f["r_err_deg"] for f in sub]))
                per_seed.append((s["acc_5cm_5deg"], s["median_t_cm"], float(np.nanmean([f["coord_l1_m"] for f in sub]))))
            if per_seed:
                m = np.mean(np.array(per_seed, np.float64), axis=0)
                seg[arm] = {"acc_5cm_5deg": float(m[0]), "median_t_cm": float(m[1]), "mean_coord_l1_m": float(m[2])}
        out.append(seg)
    return out


def segments_markdown(segs: list[dict]) -> list[str]:
    """The per-segment table of :func:`segments` (markdown lines; empty without both arms)."""
    if not segs or not all(arm in segs[0] for arm in ARMS):
        return []
    out = ["", "Along the query sequence (contiguous segments, mean over seeds):", "",
           "| queries | n | % < 5 cm, 5° control | views | views − control | median (cm) control | views "
           "| coord L1 (m) control | views |", "|" + " --- |" * 9]
    for g in segs:
        c, v = g["control"], g["views"]
        out.append(f"| {g['first']} – {g['last']} | {g['n']} | {c['acc_5cm_5deg']:.1f} | {v['acc_5cm_5deg']:.1f} | "
                   f"{v['acc_5cm_5deg'] - c['acc_5cm_5deg']:+.1f} | {c['median_t_cm']:.2f} | {v['median_t_cm']:.2f} | "
                   f"{c['mean_coord_l1_m']:.3f} | {v['mean_coord_l1_m']:.3f} |")
    return out


def results_markdown(res: dict) -> str:
    """The comparison table (mean ± std over seeds, the base net's row, the per-seed differences)."""
    info, s = res["info"], res["summary"]
    agg, diff = s["aggregate"], s["views_minus_control"]
    head = "| net | seeds | " + " | ".join(label for _, label, _, _ in SHOWN) + " |"
    out = [f"# Views vs the same-steps control: `{info['scene']}`", "",
           f"Base `{info['base']}` (step {info['base_step']}, every {info['every']}th training frame = "
           f"{info['n_real']} frames, downscale {info['downscale']}); both arms finetune it {info['steps']} steps at "
           f"lr {info['lr']:g} with the same seed; the views arm adds {info['n_selected']} selected views of "
           f"`{info['render']}` (k = {info['k']}; scene coordinates from {info.get('view_geometry', 'tsdf')}; "
           f"real share of a batch {info.get('real_fraction', 0.5):g}; pixels with colour variance over "
           f"{info.get('max_color_var', 0.02):g} ignored" + (
               f", and pixels whose colour disagrees with the nearest real frames by over {info['view_color_tol']:g}"
               if info.get("view_color_tol") else "") + "). "
           f"{info['n_queries']} test queries, confident 60 % of the "
           "correspondences, RANSAC-PnP.", "", head, "|" + " --- |" * (len(SHOWN) + 2)]
    out.append("| base (no finetuning) | 1 | " + " | ".join(f"{res['base'][k]:.{d}f}" for k, _, d, _ in SHOWN) + " |")
    for arm in ARMS:
        if arm not in agg:
            continue
        cells = []
        for k, _, d, _ in SHOWN:
            m, sd, n = agg[arm][k]
            cells.append(f"{m:.{d}f} ± {sd:.{d}f}" if n > 1 else f"{m:.{d}f}")
        out.append(f"| {arm} | {len(res['arms'][arm])} | " + " | ".join(cells) + " |")
    if diff and diff["median_t_cm"]["per_seed"]:
        cells = []
        for k, _, d, lower in SHOWN:
            x = diff[k]
            clear = abs(x["mean"]) > 2 * x["std"] and len(x["per_seed"]) > 1
            verdict = ("views better" if (x["mean"] < 0) == lower else "views worse") if clear else "within 2 std"
            cells.append(f"{x['mean']:+.{d}f} ± {x['std']:.{d}f} ({verdict})")
        out.append(f"| **views − control** | {len(diff['median_t_cm']['per_seed'])} | " + " | ".join(cells) + " |")
        out += ["", "Per-seed differences (views − control): " + "; ".join(
            f"{label} " + ", ".join(f"{v:+.{d}f}" for v in diff[k]["per_seed"]) for k, label, d, _ in SHOWN) + "."]
    p = s["plateau_check_cm"]
    if p["per_seed"]:
        out += ["", "Plateau check: the control's extra real-only steps moved the median by "
                    + ", ".join(f"{v:+.2f}" for v in p["per_seed"]) + " cm (per seed; near 0 = the base had converged)."]
    out += segments_markdown(s.get("segments", []))
    return "\n".join(out) + "\n"


def wait_for_control(run: Path, base_tc: dict, base: str, steps: int, lr: float, seed: int,
                     poll_s: float = 30.0) -> None:
    """Wait until another comparison has trained and localized the control arm ``run``; check that it is
    the same finetuning (base, steps, lr, seed) as this run's control would be."""
    report = run / "localize-confident" / "report.json"
    said = False
    while not (run / "done.json").is_file() or not report.is_file():
        if not said:
            _say(f"waiting for {run} (trained and localized by the --controls-from run)")
            said = True
        time.sleep(poll_s)
    tc = load_checkpoint(str(run))[1]["train_config"]
    want = {"init": str(base), "steps": steps, "lr": lr, "seed": seed, "extra": []}
    got = {k: tc.get(k) for k in want}
    if Path(str(got["init"])).resolve() == Path(base).resolve():
        got["init"] = want["init"]
    if got != want or tc.get("scene") != base_tc.get("scene"):
        raise SystemExit(f"--controls-from: {run} is not this comparison's control ({got} vs {want})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="base E-SCRNet run (trained on the real frames)")
    ap.add_argument("--render", required=True, help="`fastunc render` folder of the same scene")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--scene", help="scene folder (default: the base run's)")
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0 .. N-1 (default 3)")
    ap.add_argument("--seed-from", type=int, default=0,
                    help="first seed this run trains; earlier seeds are included only if both their arms are "
                         "complete (lets several processes share one --out: e.g. --seeds 2 --seed-from 1 beside "
                         "--seeds 3 --seed-from 2, then a plain --seeds 3 to gather; default 0)")
    ap.add_argument("--steps", type=int, default=1000, help="finetuning steps of each arm (default 1000)")
    ap.add_argument("--lr", type=float, default=5e-4, help="peak learning rate of each arm (default 5e-4)")
    ap.add_argument("--stop", choices=("plateau", "cap"), default="",
                    help="each arm's stopping rule (fastunc.scr_schedule; default: the base's); --steps is its cap")
    ap.add_argument("--freeze", type=int, default=None, metavar="N",
                    help="each arm keeps the first N convolutions of the base fixed (default: the base's setting, 0)")
    ap.add_argument("-k", dest="k", type=int, default=100, help="views to select (default 100)")
    ap.add_argument("--view-geometry", choices=("tsdf", "render"), default="",
                    help="scene coordinates of the views arm's rendered views (default: the base's setting, tsdf)")
    ap.add_argument("--real-fraction", type=float, default=-1.0,
                    help="share of real frames in each views-arm batch (default: the base's setting, 0.5)")
    ap.add_argument("--max-color-var", type=float, default=None,
                    help="views arm: ignore rendered pixels with colour variance over this (default: the base's "
                         "setting, 0.02)")
    ap.add_argument("--view-color-tol", type=float, default=None,
                    help="views arm: ignore rendered pixels whose colour disagrees with the view's nearest real "
                         "frames by more than this (default: the base's setting, 0 = off)")
    ap.add_argument("--segments", type=int, default=5,
                    help="cut the queries into this many contiguous runs for the per-segment table (default 5: the "
                         "test blocks of a 500-query block split)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (default 0: FASTUNC_THREADS or the cores)")
    ap.add_argument("--controls-from", metavar="OUT2",
                    help="read the control arms from another comparison of the same base, steps and lr (OUT2/arms/"
                         "control-sN, trained and localized by that run: waited for while it runs) instead of "
                         "training them again; this run trains its views arms first")
    args = ap.parse_args(argv)
    if args.seeds < 1 or args.steps < 1 or args.k < 1 or args.segments < 1 or args.threads < 0 or not 0 <= args.seed_from < args.seeds:
        ap.error("--seeds, --steps, -k and --segments must be >= 1, --threads >= 0, 0 <= --seed-from < --seeds")
    if args.real_fraction > 1:
        ap.error(f"--real-fraction must be in [0, 1], got {args.real_fraction}")
    if args.max_color_var is not None and args.max_color_var <= 0:
        ap.error(f"--max-color-var must be > 0, got {args.max_color_var}")
    if args.view_color_tol is not None and args.view_color_tol < 0:
        ap.error(f"--view-color-tol must be >= 0, got {args.view_color_tol}")
    views = {"view_geometry": args.view_geometry or None, "max_color_var": args.max_color_var,
             "view_color_tol": args.view_color_tol,
             "real_fraction": None if args.real_fraction < 0 else args.real_fraction}
    if args.controls_from and Path(args.controls_from).resolve() == Path(args.out).resolve():
        ap.error("--controls-from must be another comparison's folder than --out")
    for flag, path in (("--base", Path(args.base)), ("--render", Path(args.render))):
        if not path.exists():
            ap.error(f"{flag} {path}: not found")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _, ckpt = load_checkpoint(args.base)
    base_tc = dict(ckpt["train_config"])
    if args.scene:
        base_tc["scene"] = args.scene
    if args.stop:
        base_tc["stop"] = args.stop
    if args.freeze is not None:
        base_tc["freeze"] = args.freeze
    if base_tc.get("extra"):
        ap.error(f"--base {args.base}: trained with extra views {base_tc['extra']}; the base must be real-only")

    selection = out / "selection.json"
    if not selection.is_file():
        _say(f"select k = {args.k} views of {args.render} by the epistemic uncertainty of {args.base}")
        run_select(SelectConfig(render_dir=args.render, scr_run=args.base, k=args.k, out=str(selection),
                                threads=args.threads))
    sel = read_json(selection)
    lc = LocalizeConfig(run=args.base, scene=base_tc["scene"], threads=args.threads)
    base = localize_once(lc, Path(args.base), "base", "confident")  # into BASE/localize-confident (as the tables)
    views_tc = arm_config(args.base, base_tc, "views", 0, args.steps, args.lr, selection, out, args.threads, views)
    results = {"info": {"scene": base_tc["scene"], "base": args.base, "base_step": int(ckpt["step"]),
                        "every": base_tc["every"], "downscale": base_tc["downscale"], "n_real": int(ckpt["n_real"]),
                        "render": args.render, "k": args.k, "n_selected": len(sel["selected_frames"]),
                        "steps": args.steps, "lr": args.lr, "stop": views_tc.stop, "freeze": views_tc.freeze, **{k: getattr(views_tc, k) for k in VIEWS_INFO},
                        "n_queries": int(base.get("n_queries", 0))},
               "base": base, "arms": {arm: [] for arm in ARMS}}
    curves, frames = {}, {arm: [] for arm in ARMS}
    order = ("views", "control") if args.controls_from else ARMS
    for seed in range(args.seeds):
        arm_dir = {arm: (Path(args.controls_from) if arm == "control" and args.controls_from else out) / "arms"
                   / f"{arm}-s{seed}" for arm in ARMS}
        tcs = {arm: arm_config(args.base, base_tc, arm, seed, args.steps, args.lr, selection, arm_dir[arm],
                               args.threads, views) for arm in order}
        if seed < args.seed_from and not all((Path(tc.out) / "done.json").is_file() for tc in tcs.values()):
            _say(f"seed {seed}: left out (below --seed-from {args.seed_from} and not complete)")
            continue
        for arm, tc in tcs.items():
            if arm == "control" and args.controls_from:
                wait_for_control(Path(tc.out), base_tc, args.base, args.steps, args.lr, seed)
            else:
                train_once(tc, f"{arm}-s{seed}")
            ck = load_checkpoint(tc.out)[1]
            results["arms"][arm].append({**localize_once(lc, Path(tc.out), f"{arm}-s{seed}", "confident"),
                                         "steps": int(ck["step"]), "stop": ck.get("stop")})  # where the arm stopped
            curves[f"{arm}, seed {seed}"] = read_curve(tc.out)
            frames[arm].append(read_json(Path(tc.out) / "localize-confident" / "report.json")["frames"])
            results["summary"] = summarize(base, results["arms"])
            results["summary"]["segments"] = segments(frames, args.segments)
            atomic_write_json(out / "results.json", results)
            atomic_write_text(out / "results.md", results_markdown(results))
    plot_curves(curves, out / "curves", f"views vs control: {Path(base_tc['scene']).name}", styles=curve_styles(curves))
    print((out / "results.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
