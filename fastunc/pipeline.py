"""``fastunc pipeline SCENE`` and ``fastunc demo``: the whole method, stage after stage, resumable, with one
report.

The stages, their configs and the rules by which a stage is skipped, resumed or run again are
:mod:`fastunc.stages`'s; the report is :mod:`fastunc.report`'s. This module drives them:
:func:`run_pipeline` runs every stage of a run folder, then writes the report.

``fastunc demo`` runs all of this on the built-in demo scene (generated into ``RUN/scene`` if
absent) with :data:`fastunc.stages.DEMO_SETTINGS`: a U-NeRF of 1000 steps, an E-SCRNet trained to its
plateau (4000 steps of 4 images, L1 warm-up) and both finetuning arms of 700 steps — 8.7 min on a quiet
2-core AVX2 (Zen 3) host with the ``local`` engine (fit 239 s beside E-SCRNet 381 s, which takes the
fit's core once the fit and render end; then finetune 102 s beside control 95 s; docs/BENCHMARKS.md).

The CLI runs the stages with the ``local`` engine of :func:`fastunc.sweep.run_units` (``--engine
local``, the default): stages whose dependencies are done run side by side in child processes, each
on its share of the cores; ``--engine serial`` (and :func:`run_pipeline`'s default) runs them one
after another in this process. Both follow the same resume rules.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from .determinism import forced_on
from .report import localize_hint, result_table, write_report
from .scene_view import view_hint
from .stages import (DEMO_SETTINGS, STAGES, PipelineConfig, cli_settings, ensure_demo_scene, file_config, prepare_run,
                     run_stage, say, stage_configs)

__all__ = ["run_pipeline", "run_demo", "register_cli"]


def run_pipeline(cfg: PipelineConfig, *, redo: tuple[str, ...] = (), progress: Callable[[str], None] = say,
                 ran_before: tuple[str, ...] = (), engine: str = "serial", deterministic: bool = False) -> dict:
    """Run (or resume) every stage, then write the report; returns the report dict.

    Args:
        cfg: the pipeline config (``validate`` is called).
        redo: stages to run again even if complete (their dependents follow).
        progress: called with one line per stage event (default: ``[pipeline] ...`` on stderr).
        ran_before: steps run just before (``"scene"``: the demo's scene generation), for the report.
        engine: ``"serial"`` (in this process, in :data:`fastunc.stages.STAGES` order) or ``"local"`` (independent
            stages side by side in child processes, each on its share of the cores:
            :func:`fastunc.sweep.run_units`; ``progress`` must then be picklable, e.g. a module-level
            function). The same stages run either way, under the same rules.
        deterministic: repeat bit for bit for a fixed config, seed and ``FASTUNC_THREADS``: every stage in
            :mod:`fastunc.determinism`'s mode (``$FASTUNC_DETERMINISTIC=1`` while it runs), and under the
            local engine each stage on a fixed thread count (its own, once that many cores are free; no
            cores lent), so the stages share the cores less and the run takes longer. Without it a
            training stage's thread count follows which stages happen to run beside it, and with it the
            last bits of torch's reductions.

    Returns:
        the report (as ``RUN/report.json``); ``report["stages"]`` says which stages ran or were skipped.
    """
    if engine not in ("serial", "local"):
        raise ValueError(f"engine: expected 'serial' or 'local', got {engine!r}")
    with forced_on(deterministic):
        if engine == "local":
            from .sweep import run_units
            from .threads import num_threads
            from .units import Unit, pipeline_units, ran_before_unit

            t_all = time.perf_counter()
            before = [Unit(name, ran_before_unit, (name,)) for name in ran_before]
            units = before + pipeline_units(cfg, after=tuple(ran_before), redo=redo, progress=progress)
            # all the cores FASTUNC_THREADS allows, shared among the stages that run at once
            report = run_units(units, engine="local", cpus=num_threads(), fixed_threads=deterministic)["report"]
            progress(f"report: {Path(cfg.out) / 'report.md'} ({time.perf_counter() - t_all:.0f} s wall, "
                     f"stages side by side{', fixed threads' if deterministic else ''})")
            return report
        run = prepare_run(cfg, redo)
        configs = stage_configs(cfg)
        t_all = time.perf_counter()
        ran: set[str] = set(ran_before)
        for stage in STAGES:
            if run_stage(cfg, stage, configs=configs, ran=ran, redo=redo, progress=progress):
                ran.add(stage)
        report = write_report(cfg, ran, time.perf_counter() - t_all)
        progress(f"report: {run / 'report.md'}")
        return report


# ----------------------------------------------------------------------------------------------
# demo


def run_demo(out: str = "runs/demo", *, config: dict | None = None, redo: tuple[str, ...] = (),
             progress: Callable[[str], None] = say, engine: str = "serial", deterministic: bool = False) -> dict:
    """The pipeline on the built-in demo scene, generated into ``OUT/scene`` if absent (the other arguments:
    :func:`run_pipeline`'s)."""
    config = dict(config or {})
    bad = sorted({"scene", "out"} & set(config))
    if bad:
        raise ValueError(f"demo: {bad} cannot be configured (the scene is OUT/scene; choose OUT with --out)")
    run = Path(out)
    scene = run / "scene"
    cfg = PipelineConfig(scene=str(scene), out=str(run)).merged(DEMO_SETTINGS).merged(config)
    cfg.validate()  # bad settings fail before minutes of work
    ran = ("scene",) if ensure_demo_scene(run, progress) else ()
    return run_pipeline(cfg, redo=redo, progress=progress, ran_before=ran, engine=engine, deterministic=deterministic)


# ----------------------------------------------------------------------------------------------
# CLI


def _pipeline_cli(args) -> int:
    d = file_config(args.config)
    cfg = PipelineConfig.from_dict(d, where=args.config or "config").merged(cli_settings(args))
    if args.scene is not None:
        cfg.scene = args.scene
    if args.out is not None:
        cfg.out = args.out
    report = run_pipeline(cfg, redo=tuple(args.redo or ()), engine=args.engine, deterministic=args.deterministic)
    print(result_table(report))
    print(f"report: {Path(cfg.out) / 'report.md'}")
    print(view_hint(cfg.out))
    print(localize_hint(cfg.out))
    return 0


def _demo_cli(args) -> int:
    t0 = time.perf_counter()
    config = file_config(args.config)
    PipelineConfig.from_dict(config, where=args.config or "config")  # unknown keys fail here
    report = run_demo(args.out, config={**config, **cli_settings(args)}, redo=tuple(args.redo or ()), engine=args.engine,
                      deterministic=args.deterministic)
    print(result_table(report))
    print(f"demo: {time.perf_counter() - t0:.0f} s this run ({report['total_stage_seconds']:.0f} s over all stages); "
          f"report: {Path(args.out) / 'report.md'}")
    print(view_hint(args.out))
    print(localize_hint(args.out))
    return 0


def _common(p) -> None:
    p.add_argument("--every", type=int, help="few-view: every K-th training frame")
    p.add_argument("-k", dest="k", type=int, help="rendered views to select")
    p.add_argument("--downscale", type=int, help="image downscale of U-NeRF and E-SCRNet")
    p.add_argument("--config", help="JSON or TOML file: top-level options and one table per stage")
    p.add_argument("--redo", action="append", choices=list(STAGES), metavar="STAGE",
                   help=f"run this stage again even if complete (repeatable; one of {', '.join(STAGES)})")
    p.add_argument("--engine", choices=("local", "serial"), default="local",
                   help="local (default): independent stages side by side, each in its own process on its share "
                   "of the cores (the fit beside the base E-SCRNet, the finetuning beside its control); serial: "
                   "one after another in this process")
    p.add_argument("--deterministic", action="store_true",
                   help="repeat bit for bit for a fixed config, seed and FASTUNC_THREADS: every stage in its "
                   "deterministic mode and on a fixed thread count (no cores lent between stages; slower)")


def register_cli(sub) -> None:
    p = sub.add_parser("pipeline", help="fit → candidates → render → E-SCRNet → select → finetune → localize, "
                       "resumable, with a report",
                       description="Run the whole method on a scene; each stage is skipped when its output is "
                       "complete (see fastunc/stages.py). Writes RUN/report.md, report.json and figures/.")
    p.add_argument("scene", nargs="?", default=None, metavar="SCENE", help="scene folder (or set scene in --config)")
    p.add_argument("--out", help="run folder (default runs/pipeline)")
    _common(p)
    p.set_defaults(func=_pipeline_cli)

    d = sub.add_parser("demo", help="the whole pipeline on the built-in demo scene (about 9 minutes on 2 AVX2 Zen 3 cores)",
                       description="Generate the demo scene into OUT/scene (if absent), run the pipeline on it "
                       "and print the result table.")
    d.add_argument("--out", default="runs/demo", help="run folder (default %(default)s)")
    _common(d)
    d.set_defaults(func=_demo_cli)
