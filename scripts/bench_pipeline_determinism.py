#!/usr/bin/env python
"""`fastunc demo --deterministic`: its cost in wall time, and whether two runs repeat bit for bit.

    python scripts/bench_pipeline_determinism.py [--runs 2] [--out DIR] [--json FILE] [--engine local]
                                                 [--config FILE]

Runs ``fastunc demo`` ``--runs`` times in each mode, interleaved (default, deterministic, default, ...),
each in a fresh process with its own run folder under ``--out`` (the demo scene is made once and copied);
a run finished by an earlier invocation (its ``bench_run.json``) is read back, not run again.
Per run: the wall time of the command and of each stage (``report.json``), and the method's comparison
(views - control). Per mode: the largest absolute difference of every trained net (fit, scr, finetune,
control checkpoints: every tensor) between its first run and each later one, and whether the localized
query records (timings left out) are equal. Threads: ``$FASTUNC_THREADS`` or the available cores,
recorded. Writes a JSON and prints a table.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from fastunc.bench import machine_info
from fastunc.io import atomic_write_json, checkpoint_tensors, read_torch

NETS = ("fit", "scr", "finetune", "control")


def _max_abs_diff(a: Path, b: Path) -> float:
    ta, tb = checkpoint_tensors(read_torch(a)), checkpoint_tensors(read_torch(b))
    if ta.keys() != tb.keys():
        return float("inf")
    worst = 0.0
    for k in ta:
        x, y = ta[k], tb[k]
        if x.shape != y.shape:
            return float("inf")
        if x.numel():
            worst = max(worst, float((x.double() - y.double()).abs().max()))
    return worst


def _queries(run: Path) -> dict:
    return {net.name: [{k: v for k, v in q.items() if k != "ms"} for q in json.loads((net / "queries.json").read_text())]
            for net in sorted((run / "localize").iterdir()) if (net / "queries.json").is_file()}


def _one(out: Path, deterministic: bool, args) -> dict:
    cmd = [sys.executable, "-m", "fastunc.cli", "demo", "--out", str(out), "--engine", args.engine]
    cmd += ["--config", args.config] if args.config else []
    cmd += ["--deterministic"] if deterministic else []
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode:
        sys.exit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    rep = json.loads((out / "report.json").read_text())
    return {"out": str(out), "deterministic": deterministic, "wall_seconds": wall,
            "stage_seconds": {s["stage"]: s["seconds"] for s in rep["stages"]},
            "comparison": rep.get("comparison"),
            "results": {r["net"]: {k: r["summary"].get(k) for k in ("acc_5cm_5deg", "median_t_cm")}
                        for r in rep["results"]}}


def table(res: dict) -> str:
    """Markdown: per mode, the walls, the nets' differences from the mode's first run, and per run the
    accuracy under 5 cm/5 deg of the base, the control and the views."""
    rows = ["| mode | runs | wall (s) | max abs diff vs the first run (fit / scr / finetune / control) | queries equal | "
            "bit-identical |", "|---|---|---|---|---|---|"]
    for name, m in res["modes"].items():
        walls = ", ".join(f"{w:.0f}" for w in m["wall_seconds"])
        d = "; ".join(" / ".join(f"{x[n]:.1e}" for n in NETS) for x in m["max_abs_diff_vs_first"])
        rows.append(f"| {name} | {len(m['wall_seconds'])} | {walls} | {d} | {m['queries_equal_vs_first']} | "
                    f"{'yes' if m['bit_identical'] else 'no'} |")
    rows += ["", "| run | base / control / views < 5 cm/5° (%) | views - control (points) |", "|---|---|---|"]
    for r in res["runs"]:
        acc = " / ".join(f"{r['results'][n]['acc_5cm_5deg']:.1f}" if n in r["results"] else "-"
                         for n in ("real", "control", "finetuned"))
        c = (r.get("comparison") or {}).get("views_minus_control_acc5")
        rows.append(f"| {Path(r['out']).name} | {acc} | {'-' if c is None else f'{c:+.1f}'} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=2, help="runs per mode (>= 2 to compare)")
    p.add_argument("--out", default="runs/bench_pipeline_determinism")
    p.add_argument("--json", default="docs/bench/pipeline_determinism_demo.json")
    p.add_argument("--engine", default="local", choices=("local", "serial"))
    p.add_argument("--config", default=None, help="a pipeline config file over the demo's settings")
    args = p.parse_args(argv)
    if args.runs < 2:
        p.error("--runs: at least 2 (the modes are compared run to run)")
    root = Path(args.out)
    runs = {False: [], True: []}
    for i in range(args.runs):
        for det in (False, True):
            out = root / f"{'deterministic' if det else 'default'}-{i}"
            done = out / "bench_run.json"
            if done.is_file():  # finished by an earlier invocation: resumed, not run again
                runs[det].append(json.loads(done.read_text()))
                print(f"run {out.name}: done before ({runs[det][-1]['wall_seconds']:.0f} s)", flush=True)
                continue
            if out.exists():
                shutil.rmtree(out)
            first = runs[False][0]["out"] if runs[False] else None
            if first:  # the same scene for every run, not made again (the scene and its marker)
                shutil.copytree(Path(first) / "scene", out / "scene")
                (out / "stages").mkdir()
                shutil.copy2(Path(first) / "stages" / "scene.json", out / "stages" / "scene.json")
            print(f"run {out.name} ...", flush=True)
            r = _one(out, det, args)
            atomic_write_json(done, r)
            runs[det].append(r)
            print(f"  {r['wall_seconds']:.0f} s", flush=True)
    modes = {}
    for det, rs in runs.items():
        ref = Path(rs[0]["out"])
        diffs = [{net: _max_abs_diff(ref / net / "checkpoint.pt", Path(r["out"]) / net / "checkpoint.pt")
                  for net in NETS} for r in rs[1:]]
        same_q = [_queries(ref) == _queries(Path(r["out"])) for r in rs[1:]]
        modes["deterministic" if det else "default"] = {
            "wall_seconds": [r["wall_seconds"] for r in rs], "max_abs_diff_vs_first": diffs,
            "queries_equal_vs_first": same_q,
            "bit_identical": all(all(v == 0.0 for v in d.values()) for d in diffs) and all(same_q)}
    res = {"machine": machine_info(), "threads": os.environ.get("FASTUNC_THREADS"), "engine": args.engine,
           "config": args.config, "runs": runs[False] + runs[True], "modes": modes}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, res)
    print(table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
