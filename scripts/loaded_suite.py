#!/usr/bin/env python
"""Run the test suite beside CPU hogs: does it hold on a loaded host, and how much slower is it?

    python scripts/loaded_suite.py [--hogs 2] [--repeats 1] [--alone] [--json PATH] [-- PYTEST ARGS...]

Runs the README's test command (``python -m pytest -q``, plus any PYTEST ARGS after ``--``, e.g. one
test file) ``--repeats`` times with ``--hogs`` CPU-bound processes (a busy loop each, this script's
children, stopped at the end) running beside it; with ``--alone`` first once without them.  Records
per run: hogs, exit status, wall seconds, the pytest summary line; writes a JSON (default
``runs/loaded_suite.json``) and prints a table.  Exit status: 0 when every run passed.
"""

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path


def _hog():  # a CPU-bound busy loop until terminated
    x = 0
    while True:
        x = (x * 1103515245 + 12345) & 0xFFFFFFFF


def _run_suite(pytest_args: list[str], hogs: int) -> dict:
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_hog, daemon=True) for _ in range(hogs)]
    for p in procs:
        p.start()
    try:
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "pytest", "-q", *pytest_args], capture_output=True, text=True)
        wall = time.perf_counter() - t0
        load1 = os.getloadavg()[0]
    finally:
        for p in procs:  # only the hogs this run started, by their own handles
            p.terminate()
        for p in procs:
            p.join()
    lines = [ln for ln in r.stdout.strip().splitlines() if ln.strip()]
    summary = lines[-1] if lines else ""
    failed = [ln for ln in r.stdout.splitlines() if ln.startswith("FAILED") or ln.startswith("ERROR")]
    return {"hogs": hogs, "returncode": r.returncode, "wall_seconds": round(wall, 1), "summary": summary,
            "failed": failed, "load_average_start": load0, "load_average_end": load1}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    pytest_args = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hogs", type=int, default=2, help="CPU-bound processes beside the suite (default 2)")
    ap.add_argument("--repeats", type=int, default=1, help="loaded runs (the issue's target: 3 in a row)")
    ap.add_argument("--alone", action="store_true", help="first run the suite once without hogs")
    ap.add_argument("--json", default="runs/loaded_suite.json")
    args = ap.parse_args(own)
    if args.hogs < 0 or args.repeats < 1:
        ap.error("--hogs must be >= 0 and --repeats >= 1")
    from fastunc.bench import machine_info

    runs = []
    plan = ([0] if args.alone else []) + [args.hogs] * args.repeats
    for hogs in plan:
        print(f"[loaded_suite] pytest -q {' '.join(pytest_args)} with {hogs} hog(s) ...", file=sys.stderr, flush=True)
        runs.append(_run_suite(pytest_args, hogs))
        print(f"[loaded_suite]   {runs[-1]['summary']} ({runs[-1]['wall_seconds']} s)", file=sys.stderr, flush=True)
    report = {"machine": machine_info(), "command": "python -m pytest -q " + " ".join(pytest_args),
              "env": {k: os.environ[k] for k in ("FASTUNC_THREADS", "FASTUNC_DETERMINISTIC") if k in os.environ},
              "runs": runs, "all_passed": all(r["returncode"] == 0 for r in runs)}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    print("| run | hogs | exit | wall (s) | load avg (start / end) | pytest |")
    print("|---|---|---|---|---|---|")
    for i, r in enumerate(runs):
        print(f"| {i + 1} | {r['hogs']} | {r['returncode']} | {r['wall_seconds']} | "
              f"{r['load_average_start']:.1f} / {r['load_average_end']:.1f} | {r['summary']} |")
    print(f"-> {args.json}")
    return 0 if report["all_passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
