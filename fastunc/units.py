"""Units of work: a resumable piece of work and the units whose results it reads, the form in which
the engines of :mod:`fastunc.sweep` (serial, local processes, Ray) run everything.

A pipeline run is one unit per stage of :data:`fastunc.stages.STAGES` and one for its report
(:func:`pipeline_units`); ``fastunc pipeline`` / ``demo`` (:mod:`fastunc.pipeline`) and ``fastunc
sweep`` run those units, ``scripts/reproduce_tables.py`` adds its table rows. Each unit reserves the
CPUs it runs threads on and (under Ray) the memory it peaks at.
"""

from __future__ import annotations

import time
import uuid
from dataclasses import dataclass
from typing import Any, Callable

from .report import write_report
from .stages import STAGES, ensure_demo_scene, prepare_run, run_stage, say, stage_configs

__all__ = ["Unit", "MEMORY_GB", "GROWING_STAGES", "check_units", "pipeline_units", "demo_scene_unit", "ran_before_unit",
           "seed_settings"]

#: Memory a pipeline stage reserves under Ray (GB): its peak RSS on RedKitchen at downscale 2
#: (docs/BENCHMARKS.md: fit 1.8 GB, E-SCRNet training about 1 GB) with a margin.  Ray only counts
#: reservations; a unit that needs more is not stopped, but a node is not filled past its memory.
MEMORY_GB: dict[str, float] = {"scene": 1.0, "fit": 2.5, "candidates": 1.5, "render": 2.5, "scr": 1.5, "select": 2.0,
                               "finetune": 2.0, "control": 1.5, "localize": 1.5, "report": 1.0}


@dataclass(frozen=True)
class Unit:
    """One unit of work: ``fn(*args, inputs)`` once the units named in ``deps`` are done.

    ``inputs`` maps each dependency's name to its result.  ``fn`` must be a module-level function
    (Ray ships it to workers) and its result small and picklable (it goes back to the driver).
    """

    name: str  # unique in its sweep
    fn: Callable[..., Any]
    args: tuple = ()
    deps: tuple[str, ...] = ()  # names of units listed before this one
    cpus: int = 1  # threads it runs on = CPUs it reserves under Ray
    memory_gb: float = 1.0  # memory it reserves under Ray
    grows: bool = False  # local engine: may take cores others free while it runs (fastunc.threads.follow_grant)


def check_units(units: list[Unit]) -> None:
    """Raise ValueError unless names are unique, every dependency comes earlier in the list (the
    serial order is the list order) and every unit needs at least one CPU and some memory."""
    seen: set[str] = set()
    for u in units:
        if u.name in seen:
            raise ValueError(f"units: the name {u.name!r} is used twice")
        missing = [d for d in u.deps if d not in seen]
        if missing:
            raise ValueError(f"units: {u.name!r} depends on {missing}, which are not listed before it")
        if int(u.cpus) != u.cpus or u.cpus < 1:
            raise ValueError(f"units: {u.name!r}: cpus must be a positive integer, got {u.cpus}")
        if not u.memory_gb > 0:
            raise ValueError(f"units: {u.name!r}: memory_gb must be > 0, got {u.memory_gb}")
        seen.add(u.name)


def _stage_unit(cfg, stage: str, redo: tuple[str, ...], invocation: str, progress, inputs: dict) -> dict:
    ran = {r["stage"] for r in inputs.values() if isinstance(r, dict) and r.get("ran")}
    t0 = time.perf_counter()
    did = run_stage(cfg, stage, ran=ran, redo=redo, progress=progress, invocation=invocation)
    return {"stage": stage, "ran": did, "seconds": time.perf_counter() - t0}


def _report_unit(cfg, inputs: dict) -> dict:
    stages = [r for r in inputs.values() if isinstance(r, dict) and "stage" in r]
    return write_report(cfg, {r["stage"] for r in stages if r.get("ran")},
                        float(sum(r.get("seconds", 0.0) for r in stages)))


def demo_scene_unit(run: str, progress, inputs: dict) -> dict:
    """Unit: the demo scene in ``RUN/scene`` (generated if absent: :func:`fastunc.stages.ensure_demo_scene`)."""
    return {"stage": "scene", "ran": ensure_demo_scene(run, progress)}


#: Pipeline stages whose thread count may grow while they run (torch training loops that call
#: :func:`fastunc.threads.follow_grant`; Taichi fixes its threads when it starts).
GROWING_STAGES = ("scr", "finetune", "control")


def _stage_cpus(stage: str, configs: dict) -> int:
    from .threads import num_threads, resolve_threads

    c = configs[stage]
    if stage in ("fit", "candidates", "render"):  # Taichi kernels: all the threads it is allowed
        return num_threads()
    if stage == "localize":
        return max(resolve_threads(lc.threads) for lc in c.values())
    return resolve_threads(c.threads) if c is not None else 1  # control off: a marker only


def pipeline_units(cfg, *, prefix: str = "", after: tuple[str, ...] = (), redo: tuple[str, ...] = (),
                   progress: Callable[[str], None] | None = None, invocation: str | None = None) -> list[Unit]:
    """The stages of one pipeline run (:data:`fastunc.stages.STAGES`), then its report, as units.

    Prepares the run folder (:func:`fastunc.stages.prepare_run`: validation, ``pipeline.json``).
    Unit names are ``PREFIX + stage`` and ``PREFIX + "report"`` (the report unit's result is the report
    dict); every unit also waits for the units in ``after`` (e.g. the one that makes the scene).
    Each stage follows :func:`fastunc.stages.run_stage`'s rules, so a run folder resumes the same
    whether it was started serially, by ``fastunc pipeline`` or here.
    """
    prepare_run(cfg, redo)
    configs = stage_configs(cfg)
    invocation = invocation or uuid.uuid4().hex
    progress = progress or say
    units = [Unit(prefix + stage, _stage_unit, (cfg, stage, tuple(redo), invocation, progress),
                  deps=tuple(after) + tuple(prefix + d for d in deps), cpus=_stage_cpus(stage, configs),
                  memory_gb=MEMORY_GB[stage], grows=stage in GROWING_STAGES) for stage, deps in STAGES.items()]
    units.append(Unit(prefix + "report", _report_unit, (cfg,), deps=tuple(after) + tuple(prefix + s for s in STAGES),
                      memory_gb=MEMORY_GB["report"]))
    return units


def seed_settings(seed: int) -> dict:
    """Pipeline settings that seed every stage that draws random numbers (finetuning inherits [scr]'s)."""
    return {s: {"seed": int(seed)} for s in ("fit", "candidates", "scr", "select", "localize")}


def ran_before_unit(name: str, inputs: dict) -> dict:
    """A unit standing for a step that already ran (the demo's scene), so the report lists it."""
    return {"stage": name, "ran": True}
