#!/usr/bin/env python
"""Ray's overhead on one machine: the same pipeline serially and as Ray tasks, from empty run folders.

    python scripts/bench_sweep.py --out runs/bench-sweep            # the demo pipeline, ~2 x 5 min

Runs ``run_pipeline`` (the serial path, in this process) into ``OUT/serial`` and the same stages as
Ray tasks (:func:`fastunc.units.pipeline_units` on a local Ray started and shut down inside the
timing) into ``OUT/ray``, on one scene (the demo scene by default, generated once into
``OUT/scene``, not timed).  Writes ``OUT/bench_sweep.json`` and ``OUT/bench_sweep.md``: wall times,
Ray's start and shutdown, per-stage seconds on both paths (inside the worker for Ray) and the
overhead ``(ray wall - serial wall) / serial wall``.  The paths share the machine with whatever else
runs: the load average before and after each is recorded; ``--order`` picks which runs first.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

from fastunc.io import atomic_write_json, atomic_write_text, read_json
from fastunc.pipeline import run_pipeline
from fastunc.stages import DEMO_SETTINGS, STAGES, PipelineConfig, ensure_demo_scene
from fastunc.sweep import ray_available, run_units, start_ray
from fastunc.units import pipeline_units


def _say(msg: str) -> None:
    print(f"[bench-sweep] {msg}", file=sys.stderr, flush=True)


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def _stage_seconds(run: Path) -> dict:
    return {s: read_json(run / "stages" / f"{s}.json")["seconds"] for s in STAGES}


def bench_serial(cfg: PipelineConfig) -> dict:
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    run_pipeline(cfg, progress=_say)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "stages_s": _stage_seconds(Path(cfg.out)), "load_before": load,
            "load_after": os.getloadavg()[0]}


def bench_ray(cfg: PipelineConfig, cpus: int | None) -> dict:
    import ray

    load = os.getloadavg()[0]
    infos = {}
    t0 = time.perf_counter()
    start_ray(cpus=cpus, progress=_say)
    t_start = time.perf_counter() - t0
    run_units(pipeline_units(cfg, progress=_say), engine="ray",
              on_done=lambda u, r, info: infos.setdefault(u.name, info))
    t1 = time.perf_counter()
    ray.shutdown()
    t_end = time.perf_counter()
    return {"wall_s": t_end - t0, "start_s": t_start, "shutdown_s": t_end - t1, "stages_s": _stage_seconds(Path(cfg.out)),
            "unit_s": {n: i["seconds"] for n, i in infos.items()}, "workers": len({i["pid"] for i in infos.values()}),
            "load_before": load, "load_after": os.getloadavg()[0]}


def table(res: dict) -> str:
    s, r = res["serial"], res["ray"]
    lines = [f"Pipeline `{res['scene']}` ({res['settings']}), {res['cpu']}, {res['cores']} cores, nice {res['nice']}; "
             f"local Ray of {res['ray_cpus']} CPUs, {r['workers']} worker processes.", "",
             "| | serial | Ray |", "| --- | ---: | ---: |",
             f"| wall (s) | {s['wall_s']:.1f} | {r['wall_s']:.1f} |",
             f"| of which Ray start / shutdown (s) | | {r['start_s']:.1f} / {r['shutdown_s']:.1f} |"]
    lines += [f"| {st} (s) | {s['stages_s'][st]:.1f} | {r['stages_s'][st]:.1f} |" for st in STAGES]
    lines += [f"| load average before / after | {s['load_before']:.1f} / {s['load_after']:.1f} | "
              f"{r['load_before']:.1f} / {r['load_after']:.1f} |",
              "", f"**Ray overhead: {res['overhead_s']:+.1f} s = {100 * res['overhead']:+.1f} % of the serial wall time** "
              "(target ≤ 5 %)."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/bench-sweep", help="work folder (its serial/ and ray/ are removed first)")
    ap.add_argument("--scene", help="scene folder (default: the demo scene, generated into OUT/scene)")
    ap.add_argument("--config", help="pipeline settings (JSON/TOML) over the demo's")
    ap.add_argument("--cpus", type=int, help="CPUs of the local Ray (default: this machine's cores)")
    ap.add_argument("--order", choices=("serial-first", "ray-first"), default="serial-first")
    args = ap.parse_args(argv)
    if not ray_available():
        ap.error("Ray is not installed (pip install 'fastunc[cluster]')")
    out = Path(args.out)
    scene = Path(args.scene) if args.scene else out / "scene"
    if not args.scene:
        ensure_demo_scene(out, _say)
    extra = {}
    if args.config:
        from fastunc.fit import read_config_file

        extra = read_config_file(args.config)
    cfgs = {}
    for name in ("serial", "ray"):
        shutil.rmtree(out / name, ignore_errors=True)
        cfgs[name] = PipelineConfig(scene=str(scene.resolve()), out=str((out / name).resolve())).merged(
            DEMO_SETTINGS).merged(extra).validate()
    res = {"scene": str(scene), "settings": "demo settings" + (f" + {args.config}" if args.config else ""),
           "cpu": _cpu(), "cores": os.cpu_count(), "nice": os.nice(0), "ray_cpus": args.cpus or len(os.sched_getaffinity(0)),
           "order": args.order, "date": time.strftime("%Y-%m-%d %H:%M")}
    for name in (("serial", "ray") if args.order == "serial-first" else ("ray", "serial")):
        _say(f"{name} ...")
        res[name] = bench_serial(cfgs[name]) if name == "serial" else bench_ray(cfgs[name], args.cpus)
        _say(f"{name}: {res[name]['wall_s']:.1f} s")
    res["overhead_s"] = res["ray"]["wall_s"] - res["serial"]["wall_s"]
    res["overhead"] = res["overhead_s"] / res["serial"]["wall_s"]
    atomic_write_json(out / "bench_sweep.json", res)
    atomic_write_text(out / "bench_sweep.md", table(res))
    print(table(res))
    print(json.dumps({k: res[k] for k in ("overhead_s", "overhead")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
