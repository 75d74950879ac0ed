#!/usr/bin/env python
"""Reproduce the paper's ablation tables (III, IV, V, VI) on one scene, resumably.

One pipeline run (``fastunc pipeline``: U-NeRF fit, candidates, render, E-SCRNet on the real frames,
high-score selection, finetuning on real ∪ selected, the same-steps control, localization) is the
base; every other row reuses its fit, renders and E-SCRNet and adds only what differs:

    Table III  selection policy at the same k: low / random / high (+ the same-steps control)
    Table IV   SCRNet (L1) → + evidential (E-SCRNet) → + novel views (high-score views chosen among
               *all* candidates, no pruning, no pixel weighting: κ = 1) → + pruning (the pipeline)
    Table V    the base E-SCRNet with all / uncertain / confident correspondences (+ SCRNet, all)
    Table VI   few-view ours vs SCRNet trained on *all* training frames (same steps)

Seeds: the finetuning rows (high, low, random, no pruning, control) are repeated with seeds
0 .. N−1 (``--seeds N``; the seed drives augmentation and batch order, and the random policy's
draw); the tables give mean ± std over seeds and the per-seed values are in the JSON.  The nets
trained from scratch (E-SCRNet, SCRNet, SCRNet on all frames) have one seed.

Every unit of work writes its outputs atomically and is skipped when its report exists, so an
interrupted run resumes where it stopped (the pipeline stages resume from their checkpoints).
After every unit ``OUT/tables.md`` and ``OUT/tables.json`` are rewritten with what exists.

Engine (:mod:`fastunc.sweep`): with Ray installed (``pip install 'fastunc[cluster]'``) each unit, a
pipeline stage or a row for one seed, is a Ray task on a local Ray on this machine's cores, or on a
cluster with ``--address ADDR`` (OUT on a path every node sees); a task whose worker dies is retried
and resumes.  ``--engine serial`` (or no Ray) runs the same units one after another, as before.

    python scripts/reproduce_tables.py --demo --out runs/tables-demo             # ~25 min, 3 seeds
    python scripts/reproduce_tables.py --scene ../shared/data/7scenes-redkitchen \\
        --out runs/tables-redkitchen --seeds 3                                    # ~5 h

``--config FILE`` (as ``fastunc pipeline --config``) lays pipeline settings over the preset's
(``DEMO_SETTINGS`` for ``--demo``, :data:`SCENE_SETTINGS` otherwise).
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
from fastunc.localize import query_frames, run_localize
from fastunc.localizer import LocalizeConfig, learning_curve_point
from fastunc.stages import DEMO_SETTINGS, PipelineConfig, stage_configs
from fastunc.scr_predict import load_checkpoint
from fastunc.scr_train import cycles, run_train
from fastunc.select import run_select
from fastunc.sweep import add_engine_args, engine_options, run_units
from fastunc.threads import resolve_threads
from fastunc.units import MEMORY_GB, Unit, demo_scene_unit, pipeline_units

#: Pipeline settings for a real scene (7-Scenes-like, 640×480 at downscale 2): the pipeline's own defaults
#: (U-NeRF 1200 steps with camera refinement and per-frame colour; 200 candidates, k = 100; E-SCRNet 3000
#: steps of 32 half-side crops; finetuning and the control 1500 steps each), so the base is exactly
#: ``fastunc pipeline SCENE --every 4 --downscale 2`` (a finished one copied into OUT/pipeline is reused as it
#: is).  Two cores: ~75 min for that base, ~20 min per two finetuning rows side by side, ~45 min per SCRNet
#: (docs/BENCHMARKS.md).
SCENE_SETTINGS: dict = {"every": 4, "k": 100, "downscale": 2}
#: "No pruning": every candidate may be selected and every rendered pixel is trained on (κ = 1).
_NO_PRUNE_SELECT = {"z_min": 0.0, "max_depth_var": 1e12, "max_color_var": 1e12, "prune_out_of_bounds": False,
                    "min_reliable_fraction": 0.0, "pixel_max_color_var": 1e12, "pixel_max_depth_var": 1e12,
                    "pixel_min_opacity": 0.0}
_NO_PRUNE_TRAIN = {"max_color_var": 1e12, "max_depth_var": 1e12, "min_opacity": 0.0}
#: Finetuning rows: name -> (selection policy or None for the control, pruned?)
FINETUNE_ROWS = {"high": ("high", True), "low": ("low", True), "random": ("random", True),
                 "noprune": ("high", False), "control": (None, True)}
#: Summary keys the tables show.
KEYS = ("acc_5cm_5deg", "acc_2cm_2deg", "acc_10cm_10deg", "median_t_cm", "median_r_deg", "mean_t_cm",
        "mean_r_deg", "mean_coord_l1_m", "ransac_ms_mean", "query_ms_mean", "mean_correspondences")


def _say(msg: str) -> None:
    print(f"[tables] {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------
# tables (pure functions of the collected results: tested in tests/test_reproduce_tables.py)


def aggregate(per_seed: list[dict]) -> dict:
    """Mean and std (ddof 0; 0 for one seed) of each summary key over seeds: ``{key: (mean, std, n)}``."""
    out = {}
    for k in KEYS:
        v = np.array([s[k] for s in per_seed if k in s], np.float64)
        v = v[np.isfinite(v)]
        out[k] = (float(v.mean()), float(v.std()), int(v.size)) if v.size else (float("nan"), 0.0, 0)
    return out


def paired_differences(a: list[dict], b: list[dict], keys) -> dict:
    """Per-seed differences ``a − b`` of each summary key, seeds paired by index (a seed missing the key
    on either side is left out): ``{key: {"per_seed": [...], "mean": m, "std": s}}`` (std ddof 0; NaN
    when no seed pairs)."""
    out = {}
    for key in keys:
        d = np.array([x[key] - y[key] for x, y in zip(a, b) if key in x and key in y], np.float64)
        out[key] = {"per_seed": d.tolist(), "mean": float(d.mean()) if d.size else float("nan"),
                    "std": float(d.std()) if d.size else float("nan")}
    return out


#: The method's comparison in the tables: (summary key, label, digits)
COMPARED = (("median_t_cm", "median (cm)", 2), ("acc_5cm_5deg", "% < 5 cm, 5°", 1),
            ("acc_10cm_10deg", "% < 10 cm, 10°", 1), ("mean_coord_l1_m", "coord L1 (m)", 3))


def comparison_lines(rows: dict) -> list[str]:
    """Ours − the same-steps control per seed (issue 12's protocol) and the plateau check (the control's
    move of the base's median), from ``rows`` as in ``tables.json``; [] before a seed has both arms."""
    diff = paired_differences(rows.get("high", []), rows.get("control", []), [k for k, *_ in COMPARED])
    if not diff["median_t_cm"]["per_seed"]:
        return []
    out = ["", "## The method's own comparison: ours − the same-steps control", "",
           "| | seeds | " + " | ".join(label for _, label, _ in COMPARED) + " |",
           "| --- | ---: |" + " ---: |" * len(COMPARED),
           f"| ours − control, mean ± std | {len(diff['median_t_cm']['per_seed'])} | "
           + " | ".join(f"{diff[k]['mean']:+.{d}f} ± {diff[k]['std']:.{d}f}" for k, _, d in COMPARED) + " |",
           "| per seed | | " + " | ".join(", ".join(f"{v:+.{d}f}" for v in diff[k]["per_seed"]) for k, _, d in COMPARED)
           + " |"]
    base = (rows.get("escrnet") or [{}])[0].get("median_t_cm")
    moved = [] if base is None else [c["median_t_cm"] - base for c in rows.get("control", []) if "median_t_cm" in c]
    if moved:
        out += ["", "Plateau check: the control's real-only steps moved the base's median by "
                + ", ".join(f"{m:+.2f}" for m in moved) + " cm (per seed; near 0 = the base had converged)."]
    return out


def _cell(agg: dict, key: str, digits: int) -> str:
    m, s, n = agg[key]
    if n == 0:
        return "n/a"
    return f"{m:.{digits}f} ± {s:.{digits}f}" if n > 1 else f"{m:.{digits}f}"


def _pair(agg: dict, a: str, b: str) -> str:
    return f"{_cell(agg, a, 2)}, {_cell(agg, b, 2)}"


def tables_markdown(res: dict) -> str:
    """The four tables from ``res`` (``OUT/tables.json``'s layout: ``rows[name] = [summary per seed]``)."""
    rows, info = res["rows"], res.get("info", {})
    agg = {name: aggregate(v) for name, v in rows.items() if v}

    def line(label: str, name: str, cols, seeds: bool = False) -> str:
        cells = [label] + ([str(max(n for _, _, n in agg[name].values())) if name in agg else "0"] if seeds else [])
        cells += [c(agg[name]) if name in agg else "(not run)" for c in cols]
        return "| " + " | ".join(cells) + " |"

    acc = lambda a: _cell(a, "acc_5cm_5deg", 1)  # noqa: E731
    med = lambda a: _pair(a, "median_t_cm", "median_r_deg")  # noqa: E731
    mean = lambda a: _pair(a, "mean_t_cm", "mean_r_deg")  # noqa: E731
    l1 = lambda a: _cell(a, "mean_coord_l1_m", 3)  # noqa: E731
    k = info.get("k", "k")
    out = [f"# Paper tables on `{res.get('scene', '?')}`", "",
           f"Few-view: every {info.get('every', '?')}th training frame ({info.get('n_real', '?')} frames), "
           f"downscale {info.get('downscale', '?')}; E-SCRNet {info.get('scr_steps', '?')} steps, finetuning "
           f"+{info.get('finetune_steps', '?')} steps on real ∪ {k} rendered views (of {info.get('n_candidates', '?')} "
           f"candidates); {info.get('n_queries', '?')} test queries. Mean ± std over seeds where a row has several "
           "(the `seeds` column). E-SCRNet rows localize with the confident 60 % of correspondences, SCRNet rows "
           "with all.", "",
           "## Table IV-style: what each part brings", "",
           "| method | seeds | % < 5 cm, 5° | median (cm, °) | mean (cm, °) | coord L1 (m) |",
           "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for label, name in (("SCRNet (L1)", "scrnet"), ("+ evidential (E-SCRNet)", "escrnet"),
                        ("+ more steps, no views (control)", "control"),
                        (f"+ novel views (top-{k} of all candidates, no pruning, κ = 1)", "noprune"),
                        ("+ novel views + pruning (ours)", "high")):
        out.append(line(label, name, (acc, med, mean, l1), seeds=True))
    out += comparison_lines(rows)
    out += ["", f"## Table III-style: selection policy, same k = {k}", "",
            "| policy | seeds | median (cm, °) | mean (cm, °) | coord L1 (m) | % < 5 cm, 5° |",
            "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for label, name in (("low score", "low"), ("random", "random"), ("high score (ours)", "high"),
                        ("no views, same steps (control)", "control")):
        out.append(line(label, name, (med, mean, l1, acc), seeds=True))
    out += ["", "## Table V-style: which correspondences go into RANSAC", "",
            "| net / correspondences | % < 5 cm, 5° | median (cm, °) | corr. / query | RANSAC (ms) |",
            "| --- | ---: | ---: | ---: | ---: |"]
    cols = (acc, med, lambda a: _cell(a, "mean_correspondences", 0), lambda a: _cell(a, "ransac_ms_mean", 1))
    for label, name in (("SCRNet, all", "scrnet"), ("E-SCRNet, all", "escrnet_all"),
                        ("E-SCRNet, uncertain 40 %", "escrnet_uncertain"),
                        ("E-SCRNet, confident 60 %", "escrnet")):
        out.append(line(label, name, cols))
    out += ["", "## Table VI-style: few-view ours vs a baseline trained on all frames", "",
            "| method | % < 5 cm, 5° | median (cm, °) | mean (cm, °) |",
            "| --- | ---: | ---: | ---: |"]
    for label, name in ((f"SCRNet, all {info.get('n_all', '?')} training frames", "scrnet_all"),
                        (f"SCRNet, few-view ({info.get('n_real', '?')} frames)", "scrnet"),
                        (f"ours, few-view ({info.get('n_real', '?')} frames + {k} selected views)", "high")):
        out.append(line(label, name, (acc, med, mean)))
    if res.get("seconds"):
        out += ["", "## Wall time (seconds, this machine)", "", "| unit | seconds |", "| --- | ---: |"]
        out += [f"| {u} | {s:.0f} |" for u, s in res["seconds"].items()]
        base = res.get("pipeline_seconds")
        if base:
            out += [f"| **base pipeline, all stages** | **{base:.0f}** |"]
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------------------------
# running


class Reproduction:
    """The base pipeline and the extra rows, in ``out``; ``results`` is what ``tables.json`` holds.

    :meth:`units` is the one definition of the work and its dependencies; :meth:`run` hands it to
    :func:`fastunc.sweep.run_units`, serially (the list order) or as Ray tasks, and every finished
    unit's row is recorded and the tables rewritten (:meth:`on_done`).
    """

    def __init__(self, cfg: PipelineConfig, out: Path, seeds: int, demo_config: dict | None = None):
        self.cfg, self.out, self.seeds, self.demo = cfg, out, seeds, demo_config is not None
        self.base = Path(cfg.out)
        self.path = out / "tables.json"
        self.results = read_json(self.path) if self.path.is_file() else {}
        self.results.update(scene=cfg.scene, seeds=seeds)
        self.results.setdefault("rows", {})
        self.results.setdefault("seconds", {})

    def save(self) -> None:
        atomic_write_json(self.path, self.results)
        atomic_write_text(self.out / "tables.md", tables_markdown(self.results))

    def _record(self, row: str, seed: int, summary: dict, unit: str, seconds: float | None) -> None:
        per = self.results["rows"].setdefault(row, [])
        while len(per) <= seed:
            per.append({})
        per[seed] = {k: summary[k] for k in KEYS if k in summary}
        if seconds is not None:
            self.results["seconds"][unit] = seconds
        self.save()

    def units(self) -> list[Unit]:
        """Every unit of the tables with what it reads, in the order a serial run does them: the base
        pipeline's stages (after the demo scene), Table V's localizations of the base E-SCRNet, ours and
        the control for seeds 1 .. N−1 (seed 0's are the pipeline's), the other finetuning rows' seed 0
        (each after its selection), the SCRNets, then the other rows' seeds 1 .. N−1: an interrupted run has
        the comparison's seeds and every table's rows once before the ablation's spread over seeds."""
        configs = stage_configs(self.cfg)
        scr, ft, sel_cfg, lc = configs["scr"], configs["finetune"], configs["select"], configs["localize"]["real"]
        after = ("scene",) if self.demo else ()
        units = [Unit("scene", demo_scene_unit, (str(self.base), _say), memory_gb=MEMORY_GB["scene"])] if self.demo else []
        units += pipeline_units(self.cfg, after=after, progress=_say)
        t_mem = MEMORY_GB["finetune"]
        for mode in ("all", "uncertain"):  # Table V: the base E-SCRNet with all / the uncertain correspondences
            units.append(Unit(f"localize E-SCRNet {mode}", _localize_unit, (lc, str(self.base / "scr"), mode),
                              deps=("scr",), cpus=resolve_threads(lc.threads), memory_gb=MEMORY_GB["localize"]))
        rows = self.out / "rows"
        names = {u.name for u in units}
        def finetune_row(seed: int, name: str) -> None:
            policy, pruned = FINETUNE_ROWS[name]
            if name == "control" and not self.cfg.control:
                return
            tag = f"{name}-s{seed}"
            extra, deps = [], ["scr"]
            if policy is not None:
                sel_file = rows / f"select-{name}-s{seed}.json" if policy == "random" else rows / f"select-{name}.json"
                sel = f"select {sel_file.stem}"
                if sel not in names:  # one selection per policy (per seed for random): the first row makes it
                    sc = dataclasses.replace(sel_cfg, policy=policy, seed=seed, out=str(sel_file), previews=True,
                                             **({} if pruned else _NO_PRUNE_SELECT))
                    units.append(Unit(sel, _select_unit, (sc, name), deps=("render", "scr"), cpus=resolve_threads(sc.threads),
                                      memory_gb=MEMORY_GB["select"]))
                    names.add(sel)
                extra, deps = [str(sel_file)], deps + [sel]
            tc = dataclasses.replace(ft, out=str(rows / tag), seed=seed, extra=extra,
                                     **({} if pruned else _NO_PRUNE_TRAIN))
            units.append(Unit(f"finetune {tag}", _row_unit, (name, seed, tag, tc, lc, "confident"),
                              deps=tuple(deps), cpus=resolve_threads(tc.threads), memory_gb=t_mem, grows=True))

        # Tables III / IV: the method's own comparison first (ours and the control, every seed), then the
        # other rows' seed 0, the SCRNets (Tables IV-VI), then the other rows' further seeds
        others = [name for name in FINETUNE_ROWS if name not in ("high", "control")]
        for seed in range(1, self.seeds):
            finetune_row(seed, "high")
            finetune_row(seed, "control")
        for name in others:
            finetune_row(0, name)
        # Tables IV / V / VI: SCRNet on the real frames, then on all frames (one seed)
        for name, every in (("scrnet", self.cfg.every), ("scrnet_all", 1)):
            tc = dataclasses.replace(scr, out=str(rows / name), loss="l1", every=every)
            units.append(Unit(f"train {name}", _row_unit, (name, 0, name, tc, lc, "all"), deps=after,
                              cpus=resolve_threads(tc.threads), memory_gb=t_mem, grows=True))
        for seed in range(1, self.seeds):
            for name in others:
                finetune_row(seed, name)
        return units

    def on_done(self, unit: Unit, result, info: dict) -> None:
        """A finished unit's row goes into the tables, which are rewritten."""
        if unit.name == "report":
            self._record_base(result)
        elif isinstance(result, dict) and "row" in result:
            if "n_all" in result:
                self.results.setdefault("info", {})["n_all"] = result["n_all"]
            self._record(result["row"], result["seed"], result["summary"], unit.name, result["seconds"])

    def _record_base(self, report: dict) -> None:
        configs = stage_configs(self.cfg)
        ft = configs["finetune"]
        self.results["pipeline_seconds"] = report["total_stage_seconds"]
        for s in report["stages"]:
            self.results["seconds"][f"pipeline: {s['stage']}"] = s["seconds"]
        by_net = {r["net"]: r["summary"] for r in report["results"]}
        scr_run = read_json(self.base / "stages" / "scr.json")["summary"]  # as it ran (restarts resolved)
        self.results.setdefault("info", {}).update({
            "every": self.cfg.every, "downscale": self.cfg.downscale, "k": self.cfg.k, "n_real": scr_run["n_real"],
            "scr_steps": " + ".join(str(n) for n in scr_run.get("cycles") or [scr_run["steps"]]), "finetune_steps": ft.steps,
            "n_candidates": report["candidates"].get("n"),
            "n_queries": by_net["real"].get("n_queries"), "selected": report["selection"]["counts"]})
        self._record("escrnet", 0, by_net["real"], "", None)
        self._record("high", 0, by_net["finetuned"], "", None)
        if "control" in by_net:
            self._record("control", 0, by_net["control"], "", None)
        _say("base pipeline done")

    def run(self, **engine) -> None:
        """Run (or resume) every unit; ``engine``: :func:`fastunc.sweep.run_units`' engine options."""
        t0 = time.perf_counter()
        run_units(self.units(), on_done=self.on_done, progress=_say, **engine)
        _say(f"tables: {self.out / 'tables.md'} ({time.perf_counter() - t0:.0f} s this invocation)")


# The units' work (module-level: Ray ships them to its workers).  Each skips what its outputs say is
# done and resumes an interrupted training from its checkpoint.

#: Query frames per (scene, split, every, downscale), loaded once per process.
_FRAMES: dict = {}


def localize_once(lc: LocalizeConfig, run: Path, name: str, mode: str) -> dict:
    """Localize the queries with the net in ``run`` into ``RUN/localize-MODE`` unless its report exists;
    returns the report's summary."""
    lc = dataclasses.replace(lc, run=str(run), out=str(run / f"localize-{mode}"), mode=mode, calibrate=False)  # tables: accuracy only
    rep = Path(lc.out) / "report.json"
    if rep.is_file():
        return read_json(rep)["summary"]
    _say(f"localize {name} ({mode})")
    ckpt = load_checkpoint(lc.run)[1]
    key = (lc.scene, lc.split, lc.every, int(ckpt["train_config"]["downscale"]))
    if key not in _FRAMES:  # every net here trains at the base E-SCRNet's downscale: loaded once
        _FRAMES[key] = query_frames(lc, ckpt)
    return run_localize(lc, frames=_FRAMES[key])["summary"]


def train_once(tc, name: str) -> float | None:
    """Train (or resume) ``tc`` unless its run is complete; returns its seconds, None if skipped."""
    done = Path(tc.out) / "done.json"
    if done.is_file():
        return None
    steps = " + ".join(str(n) for n in cycles(tc)) if tc.restarts is not None else f"{tc.steps} + auto restarts"
    _say(f"train {name} -> {tc.out} ({steps} steps, loss {tc.loss})")
    t0 = time.perf_counter()
    run_train(dataclasses.replace(tc, resume=(Path(tc.out) / "checkpoint.pt").is_file()), curve_point=learning_curve_point)
    seconds = time.perf_counter() - t0
    atomic_write_json(done, {"seconds": seconds})
    return seconds


def _localize_unit(lc: LocalizeConfig, run: str, mode: str, inputs: dict) -> dict:
    t0 = time.perf_counter()
    s = localize_once(lc, Path(run), "E-SCRNet", mode)
    return {"row": f"escrnet_{mode}", "seed": 0, "summary": s, "seconds": time.perf_counter() - t0}


def _select_unit(sc, name: str, inputs: dict) -> dict:
    if not Path(sc.out).is_file():
        _say(f"select {name} -> {sc.out}")
        run_select(sc)
    return {"selection": sc.out}


def _row_unit(row: str, seed: int, tag: str, tc, lc: LocalizeConfig, mode: str, inputs: dict) -> dict:
    secs = train_once(tc, tag)
    out = {"row": row, "seed": seed, "summary": localize_once(lc, Path(tc.out), tag, mode), "seconds": secs}
    if row == "scrnet_all":
        out["n_all"] = int(load_checkpoint(tc.out)[1]["n_real"])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--scene", help="scene folder (7-Scenes-like)")
    src.add_argument("--demo", action="store_true", help="the built-in demo scene (generated into OUT/pipeline/scene)")
    ap.add_argument("--out", required=True, help="output folder (base pipeline in OUT/pipeline, rows in OUT/rows)")
    ap.add_argument("--seeds", type=int, default=3, help="seeds of the finetuning rows (default 3)")
    ap.add_argument("--config", help="pipeline settings (JSON/TOML) over the preset's")
    add_engine_args(ap)
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds: must be >= 1")
    try:
        engine = engine_options(args)
    except ValueError as e:
        ap.error(str(e))
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.out)
    extra = {}
    if args.config:
        from fastunc.fit import read_config_file

        extra = read_config_file(args.config)
    if args.demo:
        cfg = PipelineConfig(scene=str(out / "pipeline" / "scene"), out=str(out / "pipeline")).merged(DEMO_SETTINGS)
    else:
        if not Path(args.scene).is_dir():
            ap.error(f"--scene {args.scene}: not a folder")
        cfg = PipelineConfig(scene=args.scene, out=str(out / "pipeline")).merged(SCENE_SETTINGS)
    cfg = cfg.merged(extra).validate()
    out.mkdir(parents=True, exist_ok=True)
    Reproduction(cfg, out, args.seeds, extra if args.demo else None).run(**engine)
    print((out / "tables.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
