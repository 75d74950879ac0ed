"""``fastunc sweep``: pipelines (and the paper-table rows) as units of work, run serially or as Ray tasks.

A *unit* (:class:`fastunc.units.Unit`) is one resumable piece of work and the units whose results it
reads: a pipeline stage of one scene and seed (:func:`fastunc.units.pipeline_units`), or a row of the
paper tables for one seed (``scripts/reproduce_tables.py``).  A list of units is the whole definition of a sweep, and
:func:`run_units` runs that one list either

- ``serial``: in list order, in this process: what fastunc always did, no Ray needed; or
- ``local``: side by side in child processes on this machine, no Ray needed: a unit starts as soon
  as the units it depends on are done and a core is free, with an equal share of the free cores
  among the units ready at that moment (at most its ``cpus``), and cores that fall idle lent to the
  running units that can grow (torch training); ``fastunc pipeline`` / ``demo`` use it
  so that independent stages (the U-NeRF fit and the base E-SCRNet, the finetuning and its control)
  run at once; or
- ``ray``: each unit becomes a Ray task once the units it depends on are done, reserving the CPUs it
  runs threads on and the memory it peaks at.  By default on a local Ray started in this process on
  this machine's cores; ``address`` joins a running cluster (every node must see the run folders at
  the same path: a shared file system).  Ray is the optional extra ``pip install 'fastunc[cluster]'``.

``engine="auto"`` (the CLI's default) is Ray when it is installed, else serial; a local Ray that does
not start (an overloaded machine) falls back to serial with a warning: the results are the same.

Resuming and dead workers.  Every unit resumes from its own outputs (pipeline stages from their
markers and checkpoints, table rows from their ``done.json`` and reports), so a stopped sweep
continues when run again, and a Ray task whose worker dies (killed, out of memory, node lost) is
retried (``retries``) and continues from the dead worker's last checkpoint.  ``on_done`` runs in the
driver as each unit finishes: that is where tables are rewritten.

Same numbers.  A unit sets torch's thread count (and, in a Ray worker, ``FASTUNC_THREADS`` for
Taichi) to the CPUs it reserves before it runs, so it computes the same thing whatever ran before it
in the same process; on one machine the Ray path gives the serial path's tables (tests/test_sweep.py).

Ray is kept off the network: no dashboard, usage statistics off (``RAY_USAGE_STATS_ENABLED=0``).
A local Ray's workers are children of this process and inherit its ``nice`` level.

``fastunc sweep SCENE... --seeds N --out DIR`` runs the pipeline on every scene with every seed
(``DIR/<scene>/s<seed>/``, the seed set in every stage that draws random numbers) and keeps
``DIR/sweep.md`` and ``DIR/sweep.json`` (localization per scene and net, mean ± std over seeds)
up to date as pipelines finish.
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .io import atomic_write_json, atomic_write_text, remove_stale_temps
from .stages import DEMO_SETTINGS, STAGES, PipelineConfig, cli_settings, file_config
from .units import MEMORY_GB, Unit, check_units, demo_scene_unit, pipeline_units, seed_settings

__all__ = ["ENGINES", "run_units", "ray_available", "start_ray", "Sweep", "sweep_markdown", "add_engine_args",
           "engine_options", "register_cli"]

log = logging.getLogger(__name__)

ENGINES = ("auto", "ray", "serial", "local")
#: Object store of a local Ray: units pass small dicts; their data goes through the run folders.
_OBJECT_STORE_BYTES = 200 * 2**20
#: Tries of a local Ray start: Ray gives its processes 30 s to come up, which a machine busy with
#: other work at a better nice level does not always grant (measured here at load 10-16 on 2 cores).
_START_TRIES = 3


def _say(msg: str) -> None:
    print(f"[sweep] {msg}", file=sys.stderr, flush=True)


#: In a child of the local engine: the shared array of the cores granted to each unit (by slot).
_POOL_GRANTS = None


def _bind_pool(grants, log_level: int, log_format: str | None) -> None:
    """Local engine's pool initialiser: keep the shared grant array (passed at the child's spawn) and
    log as the parent does (its root level, and its handler's format when it has one: ``-v``)."""
    global _POOL_GRANTS
    _POOL_GRANTS = grants
    if log_format is not None:
        logging.basicConfig(level=log_level, format=log_format)
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True, name="exit-with-parent").start()


def _exit_with_parent(parent: int, every_s: float = 1.0) -> None:
    """A pool worker's watchdog: end the worker once its parent is gone (a ``fastunc pipeline`` or ``sweep``
    killed by SIGTERM/SIGKILL leaves its workers running, re-parented, training into the run folder).  What
    the worker had checkpointed stays; ``--resume``/a re-run continues from it."""
    while os.getppid() == parent:
        time.sleep(every_s)
    os._exit(1)


def _execute(fn: Callable, args: tuple, inputs: dict, cpus: int, in_worker: bool, slot: int | None = None) -> dict:
    """Run one unit with ``cpus`` threads; returns its result with where and how long it ran.

    ``slot``: under the local engine, a growing unit's index in the grant array, so that it follows
    what it is granted while it runs (:func:`fastunc.threads.follow_grant`); ``None`` otherwise."""
    import torch

    from .threads import bind_grant

    if in_worker:  # Taichi reads it at its (once per process) initialisation
        os.environ["FASTUNC_THREADS"] = str(int(cpus))
    torch.set_num_threads(int(cpus))
    bind_grant(_POOL_GRANTS, slot)
    t0 = time.perf_counter()
    result = fn(*args, inputs)
    return {"result": result, "seconds": time.perf_counter() - t0, "pid": os.getpid(), "host": socket.gethostname()}


def ray_available() -> bool:
    """True if Ray can be imported (the ``cluster`` extra is installed)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def run_units(units: list[Unit], *, engine: str = "serial", address: str | None = None, cpus: int | None = None,
              retries: int = 3, on_done: Callable[[Unit, Any, dict], None] | None = None,
              progress: Callable[[str], None] = _say, fixed_threads: bool = False) -> dict[str, Any]:
    """Run every unit, each after its dependencies; returns ``{name: result}``.

    Args:
        units: the sweep (see :func:`fastunc.units.check_units`); serially they run in this order.
        engine: ``"serial"``, ``"ray"`` or ``"auto"`` (Ray if installed, else serial; a local Ray that
            fails to start falls back to serial with a warning).
        address: a running Ray cluster to join (``"auto"``, ``"HOST:PORT"`` or ``"ray://HOST:PORT"``);
            ``None`` starts a local Ray in this process.  Only with the Ray engine.
        cpus: CPUs of the local Ray (default: the cores this process may use).
        retries: Ray retries of a unit whose worker died (its outputs make the retry resume).
        on_done: called in this process as ``on_done(unit, result, info)`` when a unit finishes
            (``info``: ``seconds``, ``pid``, ``host`` of the run).
        progress: one line per event.
        fixed_threads: local engine only: every unit runs on exactly ``min(unit.cpus, cpus)`` threads from
            start to end (it waits until that many cores are free; no cores are lent), so that a fixed
            seed and thread count repeat a run bit for bit (torch's reductions round by their thread
            split); the default shares and lends cores for speed.

    Raises:
        ValueError: bad arguments or units (naming them); a unit's own exception is re-raised (under
        Ray after the units still running are cancelled: their outputs resume on the next run).
    """
    if engine not in ENGINES:
        raise ValueError(f"engine: expected one of {ENGINES}, got {engine!r}")
    if cpus is not None and (int(cpus) != cpus or cpus < 1):
        raise ValueError(f"cpus: must be a positive integer, got {cpus}")
    if int(retries) != retries or retries < 0:
        raise ValueError(f"retries: must be an integer >= 0, got {retries}")
    check_units(units)
    on_done = on_done or (lambda u, r, i: None)
    asked = engine
    if engine == "auto":
        engine = "ray" if ray_available() else "serial"
        if engine == "serial" and address:
            raise ValueError("address: needs Ray, which is not installed (pip install 'fastunc[cluster]')")
    if engine in ("serial", "local") and address:
        raise ValueError("address: only with the Ray engine")
    if fixed_threads and engine != "local":
        raise ValueError(f"fixed_threads: only with the local engine, not {engine!r} (serial units share this "
                         "process's threads; Ray units run on the cpus they reserve)")
    if engine == "serial":
        return _run_serial(units, on_done, progress)
    if engine == "local":
        return _run_local(units, on_done, cpus, fixed_threads)
    if not ray_available():
        raise ValueError("engine 'ray': Ray is not installed (pip install 'fastunc[cluster]')")
    import ray

    started = False
    if not ray.is_initialized():
        try:
            # auto: one try, then the serial path (same results) rather than minutes of retries
            start_ray(address=address, cpus=cpus, progress=progress, tries=1 if asked == "auto" else _START_TRIES)
        except Exception as e:  # noqa: BLE001 - Ray raises plain Exception on a failed start
            if address or asked != "auto":
                raise
            progress(f"warning: a local Ray did not start ({type(e).__name__}: {e}); running serially")
            return _run_serial(units, on_done, progress)
        started = True
    try:
        return _run_ray(units, on_done, progress, retries)
    finally:
        if started:
            ray.shutdown()


def _run_serial(units: list[Unit], on_done, progress) -> dict[str, Any]:
    results: dict[str, Any] = {}
    for u in units:
        out = _execute(u.fn, u.args, {d: results[d] for d in u.deps}, u.cpus, in_worker=False)
        results[u.name] = out["result"]
        on_done(u, out["result"], out)
    return results


def _run_local(units: list[Unit], on_done, cpus: int | None, fixed: bool = False) -> dict[str, Any]:
    """The ``local`` engine: each unit in a fresh spawned child (its own Taichi and torch, initialised
    with the threads it was given), started once its dependencies are done and a core is free.

    Cores: a unit starts with a fair share of the free cores among the units ready then (at most its
    ``cpus``).  Cores left idle while units run are lent to the running units that grow (``grows``,
    up to their ``cpus``), and taken back when a unit becomes ready and finds no free core; the grant
    lives in shared memory that the growing unit's training loop follows once per step.  ``fixed``: a unit
    starts only when ``min(cpus, total)`` cores are free, runs on exactly that many, and nothing is lent
    (the thread counts, and with them the results, do not follow the timing).  When a unit fails, the
    units still running are stopped and its error is raised."""
    import concurrent.futures as cf
    import multiprocessing as mp

    from .threads import available_cores

    total = int(cpus or available_cores())
    ctx = mp.get_context("spawn")
    grants = ctx.RawArray("i", len(units))  # cores each unit holds now (0: not running); children read theirs
    slot = {u.name: i for i, u in enumerate(units)}
    results: dict[str, Any] = {}
    pending, running, started, peak = list(units), {}, {}, {}

    def free() -> int:
        return total - sum(grants[slot[u.name]] for u in running.values())

    def grant(u: Unit, n: int) -> None:
        grants[slot[u.name]] = n
        peak[u.name] = max(peak.get(u.name, 0), n)

    root = logging.getLogger()
    fmt = None  # the parent configured no logging (a library call): neither do the children
    if root.handlers:
        fmt = getattr(root.handlers[0].formatter, "_fmt", None) or logging.BASIC_FORMAT
    pool = cf.ProcessPoolExecutor(max_workers=total, mp_context=ctx, max_tasks_per_child=1, initializer=_bind_pool,
                                  initargs=(grants, root.getEffectiveLevel(), fmt))
    try:
        while pending or running:
            ready = [u for u in pending if all(d in results for d in u.deps)]
            while not fixed and free() < len(ready):  # ready units waiting: take back the cores lent to growing units
                lent = [u for u in running.values() if grants[slot[u.name]] > started[u.name]]
                if not lent:
                    break
                u = max(lent, key=lambda v: grants[slot[v.name]])
                grants[slot[u.name]] -= 1
            while ready and free() > 0:
                if fixed:  # its own count or nothing: wait for the cores (list order decides who goes first)
                    n = min(int(ready[0].cpus), total)
                    if free() < n:
                        break
                    u = ready.pop(0)
                else:
                    u = ready.pop(0)
                    n = max(1, min(int(u.cpus), free() // (len(ready) + 1)))  # a fair share of what is free now
                pending.remove(u)
                started[u.name] = n
                grant(u, n)
                fut = pool.submit(_execute, u.fn, u.args, {d: results[d] for d in u.deps}, n, True,
                                  slot[u.name] if u.grows and not fixed else None)
                running[fut] = u
            growing = [u for u in running.values() if u.grows and not fixed]
            while free() > 0 and any(grants[slot[u.name]] < u.cpus for u in growing):  # lend idle cores
                u = min((v for v in growing if grants[slot[v.name]] < v.cpus), key=lambda v: grants[slot[v.name]])
                grant(u, grants[slot[u.name]] + 1)
            done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                u = running.pop(fut)
                grants[slot[u.name]] = 0
                out = fut.result()  # a unit's own exception is re-raised here
                results[u.name] = out["result"]
                on_done(u, out["result"], {**out, "cpus": started[u.name], "cpus_peak": peak[u.name]})
    except BaseException:
        # a unit failed (or Ctrl-C): stop the others now rather than after their minutes of work; what
        # they wrote (markers, checkpoints) makes the next run resume them
        for proc in list((getattr(pool, "_processes", None) or {}).values()):
            proc.terminate()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return results


def start_ray(address: str | None = None, cpus: int | None = None, progress: Callable[[str], None] = _say,
              tries: int = _START_TRIES) -> dict:
    """``ray.init`` without the network: a local Ray on ``cpus`` cores (default: the cores this process
    may use), tried up to ``tries`` times, or, with ``address``, a running cluster.  Returns
    ``ray.cluster_resources()``."""
    import ray

    from .threads import available_cores

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    kw = dict(include_dashboard=False, log_to_driver=True, logging_level=logging.WARNING)
    t0 = time.perf_counter()
    if address:
        ray.init(address=address, **kw)
    else:
        for attempt in range(1, tries + 1):
            try:
                ray.init(num_cpus=int(cpus or available_cores()), object_store_memory=_OBJECT_STORE_BYTES, **kw)
                break
            except Exception as e:  # noqa: BLE001 - Ray raises plain Exception when its processes start too slowly
                ray.shutdown()
                if attempt == tries:
                    raise
                progress(f"ray: the local start failed ({e}); trying again ({attempt + 1}/{tries})")
    res = ray.cluster_resources()
    progress(f"ray: {'joined ' + address if address else 'local'}: {res.get('CPU', 0):.0f} CPUs, "
             f"{res.get('memory', 0) / 2**30:.1f} GB, {len(ray.nodes())} node(s), started in "
             f"{time.perf_counter() - t0:.1f} s")
    return res


def _check_fits(units: list[Unit]) -> None:
    import ray

    nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
    for u in units:
        if not any(r.get("CPU", 0) >= u.cpus and r.get("memory", 0) >= u.memory_gb * 2**30 for r in nodes):
            best = max(nodes, key=lambda r: r.get("CPU", 0)) if nodes else {}
            raise ValueError(f"unit {u.name!r} needs {u.cpus} CPUs and {u.memory_gb:g} GB; the largest node has "
                             f"{best.get('CPU', 0):.0f} CPUs and {best.get('memory', 0) / 2**30:.1f} GB (give the "
                             "local Ray more --cpus, or set FASTUNC_THREADS / the stage's threads lower)")


def _by_value(units: list[Unit]) -> None:
    """Functions of modules a worker cannot import (a script, a test) travel by value."""
    from ray import cloudpickle

    for u in units:
        mod = u.fn.__module__
        if mod != "__main__" and mod.split(".")[0] != "fastunc" and mod in sys.modules:
            cloudpickle.register_pickle_by_value(sys.modules[mod])


def _run_ray(units: list[Unit], on_done, progress, retries: int) -> dict[str, Any]:
    import ray

    _check_fits(units)
    _by_value(units)
    task = ray.remote(_execute)
    results: dict[str, Any] = {}
    todo, pending = list(units), {}
    while todo or pending:
        for u in [u for u in todo if all(d in results for d in u.deps)]:
            todo.remove(u)
            ref = task.options(name=u.name, num_cpus=u.cpus, memory=int(u.memory_gb * 2**30), max_retries=retries,
                               retry_exceptions=False).remote(u.fn, u.args, {d: results[d] for d in u.deps},
                                                              u.cpus, True)
            pending[ref] = u
        ready, _ = ray.wait(list(pending), num_returns=1)
        u = pending.pop(ready[0])
        try:
            out = ray.get(ready[0])
        except BaseException:
            progress(f"{u.name}: failed; cancelling the {len(pending)} unit(s) still running")
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        results[u.name] = out["result"]
        on_done(u, out["result"], out)
    return results


# ----------------------------------------------------------------------------------------------
# fastunc sweep: scenes x seeds


#: Columns of ``sweep.md``: summary key, header, digits.
_COLUMNS = (("acc_5cm_5deg", "% < 5 cm, 5°", 1), ("acc_10cm_10deg", "% < 10 cm, 10°", 1),
            ("median_t_cm", "median (cm)", 2), ("median_r_deg", "median (°)", 2), ("mean_coord_l1_m", "coord L1 (m)", 3))


def _mean_std(values: list, digits: int) -> str:
    """Mean ± std (ddof 0) of the finite values; just the value for one, ``n/a`` for none."""
    v = np.array([x for x in values if x is not None], np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "n/a"
    return f"{v.mean():.{digits}f}" + (f" ± {v.std():.{digits}f}" if v.size > 1 else "")


def sweep_markdown(res: dict) -> str:
    """``sweep.md`` from ``sweep.json``'s layout: ``scenes[scene][seed] = report results``."""
    lines = ["# fastunc sweep", "", "Localization on the test split per scene and net: mean ± std over the seeds "
             "done so far (`seeds` column); per-seed values in `sweep.json`, each run's report in "
             "`<scene>/s<seed>/report.md`.", "",
             "| scene | model | seeds | " + " | ".join(h for _, h, _ in _COLUMNS) + " |",
             "| --- | --- | ---: | " + " | ".join("---:" for _ in _COLUMNS) + " |"]
    for scene, by_seed in res["scenes"].items():
        models: dict[str, list[dict]] = {}
        for results in by_seed.values():
            for r in results:
                models.setdefault(r["model"], []).append(r["summary"])
        for model, sums in models.items():
            cells = [_mean_std([s.get(k) for s in sums], d) for k, _, d in _COLUMNS]
            lines.append(f"| {scene} | {model} | {len(sums)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


class Sweep:
    """Scenes x seeds of the pipeline in ``out``; ``results`` is what ``sweep.json`` holds."""

    def __init__(self, base, scenes: dict[str, str], seeds: int, out, demo: bool = False):
        """``base``: a PipelineConfig whose scene and out are replaced per run; ``scenes``: name -> folder."""
        self.out, self.demo = Path(out), demo
        self.results = {"seeds": seeds, "scenes": {name: {} for name in scenes}}
        self.configs = {(name, seed): base.merged({"scene": str(scene), "out": str(self.out / name / f"s{seed}"),
                                                   **seed_settings(seed)}).validate()
                        for name, scene in scenes.items() for seed in range(seeds)}
        remove_stale_temps(self.out, ("sweep.json", "sweep.md"))  # a killed sweep's table write

    def units(self, redo: tuple[str, ...] = ()) -> list[Unit]:
        units = [Unit("demo/scene", demo_scene_unit, (str(self.out / "demo"), _say), memory_gb=MEMORY_GB["scene"])] \
            if self.demo else []
        after = ("demo/scene",) if self.demo else ()
        for (name, seed), cfg in self.configs.items():
            units += pipeline_units(cfg, prefix=f"{name}/s{seed}/", after=after, redo=redo,
                                    progress=functools.partial(_tagged, f"{name}/s{seed}"))
        return units

    def on_done(self, unit: Unit, result, info: dict) -> None:
        """``run_units``' callback: a finished report goes into the tables, which are rewritten."""
        _say(f"{unit.name}: finished in {info['seconds']:.1f} s (pid {info['pid']} on {info['host']})")
        parts = unit.name.split("/")  # scene/s<seed>/<stage>, or the demo's demo/scene
        if len(parts) == 3 and parts[2] == "report":
            self.results["scenes"][parts[0]][parts[1]] = result["results"]
            self.save()

    def save(self) -> None:
        atomic_write_json(self.out / "sweep.json", self.results)
        atomic_write_text(self.out / "sweep.md", sweep_markdown(self.results))


def _tagged(tag: str, msg: str) -> None:
    print(f"[{tag}] {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------
# CLI


def add_engine_args(p: argparse.ArgumentParser) -> None:
    """``--engine``, ``--address``, ``--cpus``, ``--retries`` (also used by scripts/reproduce_tables.py)."""
    g = p.add_argument_group("engine (Ray: pip install 'fastunc[cluster]')")
    g.add_argument("--engine", choices=ENGINES, default="auto",
                   help="auto (default): Ray when installed, on a local Ray on this machine's cores, else serial")
    g.add_argument("--address", help="join this running Ray cluster (HOST:PORT, ray://HOST:PORT or auto); every "
                   "node must see the output folder at the same path")
    g.add_argument("--cpus", type=int, help="CPUs of the local Ray (default: this machine's cores)")
    g.add_argument("--retries", type=int, default=3, help="retries of a unit whose worker died (default 3)")


def engine_options(args) -> dict:
    """``run_units`` keyword arguments from :func:`add_engine_args`' flags (errors name the flag)."""
    if args.cpus is not None and args.cpus < 1:
        raise ValueError(f"--cpus: must be >= 1, got {args.cpus}")
    if args.retries < 0:
        raise ValueError(f"--retries: must be >= 0, got {args.retries}")
    if args.address and args.engine == "serial":
        raise ValueError("--address: only with --engine ray or auto")
    if args.address and args.cpus is not None:
        raise ValueError("--cpus: sets a local Ray's CPUs; a cluster joined with --address has its own")
    if args.engine == "ray" and not ray_available():
        raise ValueError("--engine ray: Ray is not installed (pip install 'fastunc[cluster]')")
    return {"engine": args.engine, "address": args.address, "cpus": args.cpus, "retries": args.retries}


def _scene_names(scenes: list[str]) -> dict[str, str]:
    names: dict[str, str] = {}
    for s in scenes:
        if not Path(s).is_dir():
            raise ValueError(f"SCENE {s}: not a folder")
        name = Path(s).resolve().name
        if name in names:
            raise ValueError(f"SCENE: {names[name]} and {s} have the same folder name {name!r}; their runs would share "
                             "OUT/<name>")
        names[name] = s
    return names


def _sweep_cli(args) -> int:
    if args.seeds < 1:
        raise ValueError(f"--seeds: must be >= 1, got {args.seeds}")
    if bool(args.scenes) == bool(args.demo):
        raise ValueError("give SCENE folders or --demo (not both)")
    engine = engine_options(args)
    file_cfg = file_config(args.config)
    bad = sorted({"scene", "out"} & set(file_cfg))
    if bad:
        raise ValueError(f"{args.config}: {bad} are set by the sweep (SCENE..., --out)")
    PipelineConfig.from_dict(file_cfg, where=args.config or "config")  # unknown keys fail here, naming the file
    base = PipelineConfig().merged(DEMO_SETTINGS if args.demo else {}).merged(file_cfg).merged(cli_settings(args))
    out = Path(args.out)
    scenes = {"demo": str(out / "demo" / "scene")} if args.demo else _scene_names(args.scenes)
    sweep = Sweep(base, scenes, args.seeds, out, demo=args.demo)
    t0 = time.perf_counter()
    units = sweep.units(redo=tuple(args.redo or ()))
    _say(f"{len(units)} units: {len(scenes)} scene(s) x {args.seeds} seed(s) into {out}")
    run_units(units, on_done=sweep.on_done, **engine)
    print((out / "sweep.md").read_text())
    print(f"sweep: {time.perf_counter() - t0:.0f} s; tables: {out / 'sweep.md'}")
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("sweep", help="the pipeline on several scenes x seeds, as Ray tasks (or serially), with a "
                       "table over seeds",
                       description="Run the pipeline on every SCENE with seeds 0..N-1 into OUT/<scene>/s<seed>/; "
                       "OUT/sweep.md and sweep.json are rewritten as pipelines finish. Each stage is a unit: on Ray "
                       "it is a task reserving its CPUs and memory, retried (and resumed) if its worker dies; "
                       "without Ray the stages run one after another. See fastunc/sweep.py.")
    p.add_argument("scenes", nargs="*", metavar="SCENE", help="scene folders")
    p.add_argument("--demo", action="store_true", help="the built-in demo scene (OUT/demo/scene) with the demo settings")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1 per scene (default 1)")
    p.add_argument("--every", type=int, help="few-view: every K-th training frame")
    p.add_argument("-k", dest="k", type=int, help="rendered views to select")
    p.add_argument("--downscale", type=int, help="image downscale of U-NeRF and E-SCRNet")
    p.add_argument("--config", help="pipeline settings (JSON or TOML, as fastunc pipeline --config)")
    p.add_argument("--redo", action="append", choices=list(STAGES), metavar="STAGE",
                   help="run this stage again in every run even if complete (repeatable)")
    add_engine_args(p)
    p.set_defaults(func=_sweep_cli)
