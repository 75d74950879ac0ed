#!/usr/bin/env python
"""Crash-resume harness: SIGKILL a stage at random points after its first checkpoint, resume it, compare.

    python scripts/crash_resume.py [--stages fit,scr] [--kills 3] [--seed 0] [--out DIR] [--json PATH]

Stages (on a small demo scene, tiny iteration counts):

* ``fit``: ``fastunc fit --deterministic`` (FitConfig.deterministic; camera refinement and per-frame colour on,
  as the defaults) with a checkpoint every few steps;
* ``scr``: E-SCRNet training (``fastunc scr train``'s ``run_train``) on one thread (``threads = 1``).

For each stage: one uninterrupted run; then per kill point a fresh run, started as its own process, is
killed with SIGKILL a random delay after its first checkpoint appeared (uniform in ``[0, --window]`` s,
drawn from ``--seed``) and resumed (``--resume``) to the end; its final checkpoint is compared with the
uninterrupted run's tensor by tensor (model, optimiser state, per-frame corrections): ``identical`` is
bit-for-bit equality.  A kill that comes after the run already ended is reported as ``killed: false``
(the resume then has nothing to do).  Threads: one for E-SCRNet; the fit uses ``$FASTUNC_THREADS`` or
the cores (deterministic mode repeats bit for bit at a fixed count).  Writes a JSON, prints a table;
exit status 0 when every resumed run matched.
"""

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

FIT_TINY = {"iters": 40, "batch_rays": 1024, "grid_resolution": 32, "ckpt_every": 8, "log_every": 8,
            "pose_warmup": 8, "seed": 0, "deterministic": True,
            "field": {"n_levels": 8, "log2_table_size": 14, "base_resolution": 8, "finest_resolution": 128,
                      "hidden": 32, "color_hidden": 32},
            "march": {"step": 0.02, "guide_step": 0.01, "max_samples": 128}}
SCR_TINY = {"steps": 60, "every": 1, "downscale": 1, "width": 16, "head_width": 32, "batch_size": 4, "lr": 5e-3,
            "ckpt_every": 10, "log_every": 10, "restart": 0.5, "restarts": 1, "threads": 1, "seed": 0,
            "eval_split": ""}


def _child(stage: str, cfg_path: str, resume: bool) -> int:
    """Run one stage in this process (the harness starts and kills it)."""
    cfg = json.loads(Path(cfg_path).read_text())
    if stage == "fit":
        from fastunc.fit import FitConfig, fit

        fit(FitConfig.from_dict(cfg, where=cfg_path), resume=resume, progress=False)
    else:
        from dataclasses import replace

        from fastunc.config import from_dict
        from fastunc.scr_train import TrainConfig, run_train

        run_train(replace(from_dict(TrainConfig, cfg, cfg_path), resume=resume))
    return 0


def _start(stage: str, cfg_path: Path, resume: bool) -> subprocess.Popen:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", stage, str(cfg_path)]
    return subprocess.Popen(cmd + (["--resume"] if resume else []), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def _finish(p: subprocess.Popen, what: str) -> None:
    _, err = p.communicate()
    if p.returncode != 0:
        raise RuntimeError(f"{what} failed (exit {p.returncode}):\n{err[-2000:]}")


def _config(stage: str, scene: Path, out: Path) -> Path:
    cfg = {**(FIT_TINY if stage == "fit" else SCR_TINY), "scene": str(scene), "out": str(out)}
    path = out.parent / f"{out.name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(cfg))
    return path


def _tensors(ck: dict, stage: str) -> dict:
    """The state a resumed run must reproduce: {name: tensor}."""
    import torch

    out = {}

    def walk(prefix, v):
        if isinstance(v, torch.Tensor):
            out[prefix] = v
        elif isinstance(v, dict):
            for k, x in v.items():
                walk(f"{prefix}.{k}", x)
        elif isinstance(v, (list, tuple)):
            for i, x in enumerate(v):
                walk(f"{prefix}[{i}]", x)

    keys = ("model", "optimizer", "appearance", "poses") if stage == "fit" else ("state_dict", "optimizer")
    for k in keys:
        if k in ck:
            walk(k, ck[k])
    return out


def compare(run_a: Path, run_b: Path, stage: str) -> dict:
    """Bit-for-bit comparison of two runs' final checkpoints: identical, tensors compared, the worst one."""
    import torch

    a = torch.load(run_a / "checkpoint.pt", weights_only=False, map_location="cpu")
    b = torch.load(run_b / "checkpoint.pt", weights_only=False, map_location="cpu")
    step = "iteration" if stage == "fit" else "step"
    ta, tb = _tensors(a, stage), _tensors(b, stage)
    worst, worst_key = 0.0, None
    same = set(ta) == set(tb) and a[step] == b[step]
    for k in ta:
        if k not in tb or ta[k].shape != tb[k].shape:
            same = False
            continue
        if not torch.equal(ta[k], tb[k]):
            same = False
            d = float((ta[k].double() - tb[k].double()).abs().max())
            if d >= worst:
                worst, worst_key = d, k
    return {"identical": same, "tensors": len(ta), "max_abs_diff": worst, "worst": worst_key,
            "final_step": b[step]}


def kill_and_resume(stage: str, scene: Path, out: Path, delay: float, poll: float = 0.05) -> dict:
    """One kill point: start, SIGKILL ``delay`` s after the first checkpoint appears, resume to the end."""
    import torch

    cfg = _config(stage, scene, out)
    p = _start(stage, cfg, resume=False)
    ck = out / "checkpoint.pt"
    while not ck.exists() and p.poll() is None:
        time.sleep(poll)
    time.sleep(delay)
    killed = p.poll() is None
    if killed:
        os.kill(p.pid, signal.SIGKILL)  # the child this harness started, by its pid
    p.communicate()
    step_key = "iteration" if stage == "fit" else "step"
    at = int(torch.load(ck, weights_only=False, map_location="cpu")[step_key]) if ck.exists() else None
    leftovers = sorted(f.name for f in out.iterdir() if f.name.endswith(".tmp"))
    r = _start(stage, cfg, resume=True)
    _finish(r, f"{stage} --resume after a kill")
    return {"stage": stage, "delay_s": round(delay, 3), "killed": killed, "checkpoint_step_at_kill": at,
            "temp_files_left": leftovers}


def run_stage(stage: str, scene: Path, root: Path, delays: list[float]) -> list[dict]:
    """An uninterrupted run of ``stage`` under ``root/stage/straight``, then one killed and resumed run per
    delay (s after the first checkpoint), each compared with it."""
    straight = root / stage / "straight"
    t0 = time.perf_counter()
    _finish(_start(stage, _config(stage, scene, straight), resume=False), f"{stage} (uninterrupted)")
    print(f"[crash_resume] {stage}: uninterrupted run {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    rows = []
    for i, delay in enumerate(delays):
        row = kill_and_resume(stage, scene, root / stage / f"kill{i}", delay)
        row.update(compare(straight, root / stage / f"kill{i}", stage))
        rows.append(row)
        print(f"[crash_resume] {stage} kill {i}: +{delay:.2f} s, killed={row['killed']} at step "
              f"{row['checkpoint_step_at_kill']}, identical={row['identical']}", file=sys.stderr, flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--child", nargs=2, metavar=("STAGE", "CONFIG"), help=argparse.SUPPRESS)
    ap.add_argument("--resume", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--stages", default="fit,scr", help="comma-separated: fit, scr (default both)")
    ap.add_argument("--kills", type=int, default=3, help="kill points per stage")
    ap.add_argument("--window", type=float, default=4.0, help="kill within this many s after the first checkpoint")
    ap.add_argument("--seed", type=int, default=0, help="seed of the kill delays")
    ap.add_argument("--scene", help="scene folder (default: a 40 x 30 demo scene made under --out)")
    ap.add_argument("--out", default="runs/crash_resume")
    ap.add_argument("--json", default=None, help="report (default OUT/crash_resume.json)")
    args = ap.parse_args(argv)
    if args.child:
        return _child(args.child[0], args.child[1], args.resume)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    bad = sorted(set(stages) - {"fit", "scr"})
    if bad or not stages:
        ap.error(f"--stages: unknown stage(s) {bad}; choose from fit, scr")
    if args.kills < 1 or args.window < 0:
        ap.error("--kills must be >= 1 and --window >= 0")
    root = Path(args.out)
    scene = Path(args.scene) if args.scene else root / "scene"
    if not args.scene and not (scene / "scene.json").is_file():
        from fastunc.demo_scene import make_demo_scene

        make_demo_scene(scene, width=40, height=30, n_train=16, n_test=3, supersample=1)
    rng = random.Random(args.seed)
    rows = [r for s in stages for r in run_stage(s, scene, root, [rng.uniform(0.0, args.window) for _ in range(args.kills)])]
    from fastunc.bench import machine_info

    report = {"machine": machine_info(), "seed": args.seed, "window_s": args.window, "scene": str(scene),
              "fit_config": FIT_TINY, "scr_config": SCR_TINY, "rows": rows,
              "all_identical": all(r["identical"] and not r["temp_files_left"] for r in rows)}
    path = Path(args.json or root / "crash_resume.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n")
    print("| stage | kill after 1st ckpt (s) | killed | checkpoint step at kill | final step | tensors | "
          "bit-identical |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['stage']} | {r['delay_s']} | {r['killed']} | {r['checkpoint_step_at_kill']} | {r['final_step']} | "
              f"{r['tensors']} | {r['identical']} |")
    print(f"-> {path}")
    return 0 if report["all_identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
