#!/usr/bin/env python
"""Crash-resume harness: SIGKILL a stage at random points, resume it, compare with an uninterrupted run.

    python scripts/crash_resume.py [--stages fit,scr,finetune,render,select,pipeline,sweep] [--kills 3] [--seed 0]
                                   [--out DIR] [--json PATH]

Stages (on small demo scenes, tiny iteration counts):

* ``fit``: ``fastunc fit --deterministic`` (FitConfig.deterministic; camera refinement and per-frame colour on,
  as the defaults) with a checkpoint every few steps;
* ``scr``: E-SCRNet training (``fastunc scr train``'s ``run_train``) on one thread (``threads = 1``);
* ``finetune``: the finetuning of ``scr``'s uninterrupted net (``--init``) under the plateau rule (:data:`FT_TINY`:
  validation frames, the plateau called mid-run, so its schedule state is resumed as well);
* ``render``: ``fastunc render FIT --candidates poses.txt --out DIR`` (24 candidate views of a tiny fit, 80 x 60);
* ``select``: ``fastunc select RENDER --scr NET`` (:data:`SELECT_ARGS`) on the render stage's views with the scr
  stage's net;
* ``sweep``: ``fastunc sweep SCENE --seeds 2 --engine serial`` of the pipeline of :data:`PIPE_TINY`;
* ``pipeline``: ``fastunc pipeline SCENE --out RUN --engine serial --config CFG`` (:data:`PIPE_SCRIPT` on a
  64 x 48 scene; in-process stages, nets on one thread, the fit deterministic).

fit, scr, finetune: one uninterrupted run; then per kill point a fresh run, started as its own process, is killed with
SIGKILL a random delay after its first checkpoint appeared (uniform in ``[0, --window]`` s, drawn from
``--seed``) and resumed (``--resume``) to the end; its final checkpoint is compared with the uninterrupted
run's tensor by tensor (model, optimiser state, per-frame corrections): ``identical`` is bit-for-bit equality.
A kill that comes after the run already ended is reported as ``killed: false`` (the resume then has nothing
to do).

render: killed after its first view's colour PNG appeared plus a random share (0-0.9) of the rest of the
uninterrupted render's time, then the same command again; every ``frames/`` file compared (PNGs and poses
byte for byte, the ``unc.npz`` arrays bit for bit: the zip headers carry a write time) and ``summary.json``
without :data:`RENDER_VOLATILE` (timings and the rendered / skipped counts of the invocation).

select: killed a random share (0.5-1) of the uninterrupted run's time in (its start-up included), then the same
command again; selection.json compared without its wall time, its CSV and figure byte for byte.

sweep: killed right after a random seed's random stage marker appeared or at a random share of its time, then the
same command again; sweep.json (without timings) and every seed's pipeline outputs compared as the pipeline's, and
per seed folder the stages checked against the markers present at the kill as below.

pipeline: killed either right after a random stage's marker ``RUN/stages/STAGE.json`` appeared (between
stages) or at a random share of the uninterrupted run's time, then the same command again; compared:
``report.json``, ``select/selection.json`` and each net's ``localize/NET/*.json`` without timing keys
(:data:`REPORT_VOLATILE`; run paths replaced), each ``localize/NET/poses.txt`` byte for byte; and the
re-run's stage lines against the markers present at the kill: every complete stage skipped with its marker
untouched, none skipped that was not complete, every marker there at the end.

Threads: one for E-SCRNet; the fit uses ``$FASTUNC_THREADS`` or the cores (deterministic mode repeats bit
for bit at a fixed count).  Writes a JSON, prints a Markdown table (one row per kill point, then one per
stage); exit status 0 when every resumed run matched and left no temporary file.
"""

import argparse
import json
import os
import random
import re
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
    if "argv" in cfg:  # render, pipeline: the command line as a user types it
        from fastunc.cli import main as cli_main

        return cli_main(cfg["argv"])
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


def _finish(p: subprocess.Popen, what: str) -> str:
    """Wait for a child; its stderr (RuntimeError with its tail if it failed)."""
    _, err = p.communicate()
    if p.returncode != 0:
        raise RuntimeError(f"{what} failed (exit {p.returncode}):\n{err[-2000:]}")
    return err


#: The finetuning (``fastunc scr train --init``) of the scr stage's uninterrupted net, under the plateau rule with
#: validation frames (every 2nd frame trained, the others validate) and a tolerance no tiny net meets, so kills land
#: before and after its plateau decision and its schedule state must resume too
FT_TINY = {**SCR_TINY, "every": 2, "restart": 0.0, "l1_warmup": 0.0, "stop": "plateau", "val_frames": 4,
           "val_tol": 0.5, "val_patience": 2}


def _config(stage: str, scene: Path, out: Path) -> Path:
    base = {"fit": FIT_TINY, "scr": SCR_TINY, "finetune": FT_TINY}[stage]
    cfg = {**base, "scene": str(scene), "out": str(out)}
    if stage == "finetune":  # from the scr stage's uninterrupted net (run_stage trains it first if missing)
        cfg["init"] = str(out.parent.parent / "scr" / "straight")
    path = out.parent / f"{out.name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(cfg))
    return path


def _tensors(ck: dict, stage: str) -> dict:
    """The state a resumed run must reproduce: {name: tensor}."""
    from fastunc.io import checkpoint_tensors

    keys = ("model", "optimizer", "appearance", "poses") if stage == "fit" else ("state_dict", "optimizer")
    return checkpoint_tensors({k: ck[k] for k in keys if k in ck})


def compare(run_a: Path, run_b: Path, stage: str) -> dict:
    """Bit-for-bit comparison of two runs' final checkpoints: identical, tensors compared, the worst one."""
    import torch

    a = torch.load(run_a / "checkpoint.pt", weights_only=False, map_location="cpu")
    b = torch.load(run_b / "checkpoint.pt", weights_only=False, map_location="cpu")
    step = "iteration" if stage == "fit" else "step"
    ta, tb = _tensors(a, stage), _tensors(b, stage)
    worst, worst_key = 0.0, None
    same = set(ta) == set(tb) and a[step] == b[step] and a.get("stop") == b.get("stop")  # (E-SCRNet: its schedule)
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
    at_kill = sorted(f.name for f in out.iterdir() if f.name.endswith(".tmp"))  # a write the kill cut short
    r = _start(stage, cfg, resume=True)
    _finish(r, f"{stage} --resume after a kill")
    return {"stage": stage, "delay_s": round(delay, 3), "killed": killed, "checkpoint_step_at_kill": at,
            "temps_at_kill": at_kill,  # what the resume must clear: none may be left after it
            "temp_files_left": sorted(f.name for f in out.iterdir() if f.name.endswith(".tmp"))}


def run_stage(stage: str, scene: Path, root: Path, delays: list[float]) -> list[dict]:
    """An uninterrupted run of ``stage`` under ``root/stage/straight``, then one killed and resumed run per
    delay (s after the first checkpoint), each compared with it."""
    straight = root / stage / "straight"
    if stage == "finetune" and not (root / "scr" / "straight" / "checkpoint.pt").is_file():
        _finish(_start("scr", _config("scr", scene, root / "scr" / "straight"), resume=False), "scr (finetune's base)")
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


# ----------------------------------------------------------------------------------------------
# render and the pipeline: run as the CLI, killed at a random time into the run

RENDER_TINY = {"candidates": 24, "width": 80, "height": 60}
#: The pipeline on the 40 x 30 scene: every 2nd of 16 training frames, a few dozen steps everywhere (as
#: tests/test_pipeline.py's TINY); single-threaded nets, checkpoints often so kills land between them.
PIPE_TINY = {
    "every": 2, "k": 3,
    "fit": {"iters": 30, "batch_rays": 1024, "grid_resolution": 32, "grid_warmup": 10, "grid_update_every": 10,
            "ckpt_every": 10, "log_every": 10, "deterministic": True,
            "field": {"n_levels": 8, "log2_table_size": 14, "base_resolution": 8, "finest_resolution": 128,
                      "hidden": 32, "color_hidden": 32},
            "march": {"step": 0.02, "guide_step": 0.01, "max_samples": 128}},
    "candidates": {"n": 6},
    "render": {"previews": False},
    "scr": {"steps": 40, "width": 8, "head_width": 16, "batch_size": 4, "ckpt_every": 10, "log_every": 10,
            "threads": 1},
    "finetune": {"steps": 20, "ckpt_every": 10},
    "select": {"threads": 1, "max_depth_var": 10.0, "max_color_var": 10.0},
    "localize": {"iterations": 200, "threads": 1},
}
#: The script's pipeline (a 64 x 48 scene of 12 training frames, every 3rd): nets trained long enough that some
#: test queries localize (poses.txt written) and views are selected (min_reliable_fraction 0: the tiny fit's
#: views are noisy), so the finetuning trains on rendered views
PIPE_SCRIPT = {**PIPE_TINY, "every": 3,
               "scr": {**PIPE_TINY["scr"], "steps": 200, "width": 16, "head_width": 32, "ckpt_every": 50},
               "finetune": {"steps": 60, "ckpt_every": 20},
               "select": {**PIPE_TINY["select"], "min_reliable_fraction": 0.0}}
#: summary.json's aggregate fields that describe the invocation rather than the views: timings and how many
#: views this invocation rendered (a resumed render re-reads the views its killed run wrote)
RENDER_VOLATILE = ("render_seconds", "rays_per_s", "views_per_minute", "n_rendered", "n_skipped")
#: report.json keys left out of the comparison: timings (keys ending so) and the per-stage ran/skipped table
#: (checked on the markers instead)
REPORT_VOLATILE = ("stages", "seconds", "_seconds", "_s", "ms", "_ms", "_ms_mean", "_ms_median",
                   "views_per_minute", "finished")
STAGE_NAMES = ("fit", "scr", "finetune", "render", "select", "pipeline", "sweep")
PIPE_ORDER = ("fit", "candidates", "render", "scr", "select", "finetune", "control", "localize")


def _cli_config(path: Path, argv: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"argv": [str(a) for a in argv]}))
    return path


def render_setup(scene: Path, root: Path) -> tuple[Path, Path]:
    """A tiny deterministic fit and a candidates file for the render kills (made once under ``root/render``)."""
    fit_run, poses = root / "render" / "fit", root / "render" / "poses.txt"
    if not (fit_run / "checkpoint.pt").is_file():
        _finish(_start("fit", _config("fit", scene, fit_run), resume=False), "fit for render")
    if not poses.is_file():
        cfg = _cli_config(root / "render" / "candidates.json",
                          ["candidates", fit_run, "-n", RENDER_TINY["candidates"], "--out", poses])
        _finish(_start("cli", cfg, resume=False), "candidates for render")
    return fit_run, poses


def _render_argv(fit_run: Path, poses: Path, out: Path) -> list:
    return ["render", fit_run, "--candidates", poses, "--out", out, "--width", RENDER_TINY["width"],
            "--height", RENDER_TINY["height"]]


def _json_strip(x, volatile: tuple[str, ...], paths: dict[str, str]):
    """``x`` without the ``volatile`` keys (anywhere), run-folder paths replaced by a placeholder."""
    if isinstance(x, dict):  # a volatile key starting with "_" is a suffix
        return {k: _json_strip(v, volatile, paths) for k, v in x.items()
                if k not in volatile and not any(v_.startswith("_") and k.endswith(v_) for v_ in volatile)}
    if isinstance(x, list):
        return [_json_strip(v, volatile, paths) for v in x]
    if isinstance(x, str):
        for a, b in paths.items():
            x = x.replace(a, b)
    return x


def _first_difference(a, b, where="") -> str | None:
    if type(a) is not type(b):
        return f"{where}: {a!r} != {b!r}"
    if isinstance(a, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{where}.{k}: only in {'straight' if k in a else 'resumed'}"
            d = _first_difference(a[k], b[k], f"{where}.{k}")
            if d:
                return d
        return None
    if isinstance(a, list):
        if len(a) != len(b):
            return f"{where}: length {len(a)} != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            d = _first_difference(x, y, f"{where}[{i}]")
            if d:
                return d
        return None
    same = a == b or (isinstance(a, float) and a != a and b != b)  # NaN matches NaN
    return None if same else f"{where}: {a!r} != {b!r}"


def compare_render(a: Path, b: Path) -> dict:
    """Two render folders: every view's colour and depth PNG and pose bytes, its uncertainty arrays bit for bit
    (the npz's zip headers carry a write time, so the arrays, not the file bytes), and summary.json without
    :data:`RENDER_VOLATILE` and the output path."""
    import numpy as np

    fa, fb = a / "frames", b / "frames"
    names = sorted(p.name for p in fa.iterdir())
    diffs = []
    if names != sorted(p.name for p in fb.iterdir()):
        diffs.append("frames/: different file lists")
    n = 0
    for name in names:
        if not (fb / name).is_file():
            continue
        n += 1
        if name.endswith(".npz"):
            with np.load(fa / name) as za, np.load(fb / name) as zb:
                if sorted(za.files) != sorted(zb.files) or not all(
                        za[k].dtype == zb[k].dtype and np.array_equal(za[k], zb[k]) for k in za.files):
                    diffs.append(f"frames/{name}: arrays differ")
        elif (fa / name).read_bytes() != (fb / name).read_bytes():
            diffs.append(f"frames/{name}: bytes differ")
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    sa.pop("out"), sb.pop("out")  # the output folder's own path
    sa, sb = _json_strip(sa, RENDER_VOLATILE, {}), _json_strip(sb, RENDER_VOLATILE, {})
    d = _first_difference(sa, sb, "summary.json")
    if d:
        diffs.append(d)
    return {"identical": not diffs, "files_compared": n, "differences": diffs[:10],
            "views": len(sb["views"])}


def _markers(run: Path) -> dict[str, int]:
    """Complete stages of a pipeline run folder: {stage: its marker's mtime in ns}."""
    d = run / "stages"
    if not d.is_dir():
        return {}
    return {p.stem: p.stat().st_mtime_ns for p in d.glob("*.json") if not p.stem.endswith(".started")}


def _pipe_argv(scene: Path, run: Path, cfg: Path) -> list:
    return ["pipeline", scene, "--out", run, "--engine", "serial", "--config", cfg]


def _stage_events(stderr: str) -> dict[tuple[str, str], str]:
    """The stage lines of a pipeline (``[pipeline] i/n STAGE: ...``) or a sweep (``[SCENE/sSEED] i/n STAGE: ...``)
    -> {(tag, stage): skipped | ran | resumed}."""
    ev = {}
    for line in stderr.splitlines():
        m = re.match(r"\[([^\]]+)\] \d+/\d+ (\w+): (.*)", line)
        if not m:
            continue
        tag, stage, what = m.groups()
        if what.startswith("complete, skipped"):
            ev[tag, stage] = "skipped"
        elif what.startswith("resuming"):
            ev[tag, stage] = "resumed"
        elif "running" in what:
            ev[tag, stage] = "ran"
    return ev


def _stage_checks(done: dict[str, int], after: dict[str, int], ev: dict[str, str]) -> dict:
    """One pipeline run folder's stages across a kill: ``done`` / ``after`` its markers at the kill / at the end
    (:func:`_markers`), ``ev`` the re-run's stage lines for it: finished stages that ran again (or whose marker
    changed), unfinished ones that were skipped, markers missing at the end."""
    complete = [s for s in PIPE_ORDER if s in done]
    return {"complete_at_kill": complete,
            "rerun_finished": [s for s in complete if ev.get(s) != "skipped" or after.get(s) != done[s]],
            "skipped_unfinished": [s for s in PIPE_ORDER if s not in done and ev.get(s) == "skipped"],
            "markers_missing_after": [s for s in PIPE_ORDER if s not in after]}


def _json_difference(a: Path, b: Path, rel: str, volatile: tuple[str, ...]) -> str | None:
    """The first difference of the JSON file ``rel`` of two output folders, without the ``volatile`` keys and each
    folder's own path replaced (``"REL: missing"`` when only ``a`` has it); None when they match."""
    if not (b / rel).is_file():
        return f"{rel}: missing"
    ja, jb = (_json_strip(json.loads((d / rel).read_text()), volatile, {str(d): "RUN"}) for d in (a, b))
    return _first_difference(ja, jb, rel)


def compare_pipeline(a: Path, b: Path) -> dict:
    """report.json and each net's localize/NET/report.json and queries.json (without :data:`REPORT_VOLATILE`,
    run paths replaced), every net's localized poses.txt byte for byte and the selection."""
    jsons = ["report.json", "select/selection.json"] + sorted(
        str(p.relative_to(a)) for p in (a / "localize").glob("*/*.json"))
    diffs = [d for d in (_json_difference(a, b, rel, REPORT_VOLATILE) for rel in jsons) if d]
    poses = sorted(p.relative_to(a) for p in (a / "localize").rglob("poses.txt"))
    for p in poses:
        if not (b / p).is_file() or (a / p).read_bytes() != (b / p).read_bytes():
            diffs.append(f"{p}: differs")
    return {"identical": not diffs, "json_files": len(jsons), "poses_files": len(poses), "differences": diffs[:10]}


def _wait_kill(p: subprocess.Popen, ready, delay: float, poll: float = 0.02) -> tuple[bool, float]:
    """Wait until ``ready()`` (or the end), then ``delay`` s; SIGKILL the child if still running."""
    t0 = time.perf_counter()
    while not ready() and p.poll() is None:
        time.sleep(poll)
    time.sleep(delay)
    killed = p.poll() is None
    if killed:
        os.kill(p.pid, signal.SIGKILL)  # the child this harness started, by its pid
    p.communicate()
    return killed, time.perf_counter() - t0


def _timed(stage, cfg, what, ready=None) -> tuple[float, float | None]:
    """An uninterrupted run: its wall time and when ``ready()`` first held."""
    t0, at = time.perf_counter(), None
    p = _start(stage, cfg, resume=False)
    while p.poll() is None:
        if at is None and ready is not None and ready():
            at = time.perf_counter() - t0
        time.sleep(0.02)
    _finish(p, what)
    return time.perf_counter() - t0, at


def run_render(scene: Path, root: Path, fractions: list[float]) -> list[dict]:
    """``fastunc render`` uninterrupted, then per kill point a fresh render SIGKILLed after its first view is
    written plus ``fraction`` of the rest of the uninterrupted run's time, re-run (the same command), compared."""
    fit_run, poses = render_setup(scene, root)
    straight = root / "render" / "straight"
    first = lambda d: (lambda: (d / "frames").is_dir() and any((d / "frames").glob("*.color.png")))  # noqa: E731
    total, at = _timed("cli", _cli_config(root / "render" / "straight.json", _render_argv(fit_run, poses, straight)),
                       "render (uninterrupted)", first(straight))
    at = at if at is not None else total
    print(f"[crash_resume] render: uninterrupted run {total:.1f} s (first view at {at:.1f} s)", file=sys.stderr,
          flush=True)
    rows = []
    for i, f in enumerate(fractions):
        out = root / "render" / f"kill{i}"
        cfg = _cli_config(root / "render" / f"kill{i}.json", _render_argv(fit_run, poses, out))
        delay = f * max(total - at, 0.0)
        killed, _ = _wait_kill(_start("cli", cfg, resume=False), first(out), delay)
        views_at_kill = len(list((out / "frames").glob("*.color.png"))) if (out / "frames").is_dir() else 0
        at_kill = sorted(str(p.relative_to(out)) for p in out.rglob("*.tmp*"))
        _finish(_start("cli", cfg, resume=False), "render re-run after a kill")
        row = {"stage": "render", "delay_s": round(delay, 3), "killed": killed, "views_at_kill": views_at_kill,
               "temps_at_kill": at_kill, "temp_files_left": sorted(str(p.relative_to(out)) for p in out.rglob("*.tmp*")),
               **compare_render(straight, out)}
        rows.append(row)
        print(f"[crash_resume] render kill {i}: +{delay:.2f} s, killed={killed} with {views_at_kill}/"
              f"{row['views']} views, identical={row['identical']} {row['differences'][:2]}", file=sys.stderr,
              flush=True)
    return rows


def run_pipeline_kills(scene: Path, root: Path, points: list, config: dict | None = None) -> list[dict]:
    """``fastunc pipeline --engine serial`` uninterrupted, then per kill point a fresh run SIGKILLed either a
    fraction (a float in [0, 1)) of the uninterrupted run's time in, or right after a stage's marker appeared
    (``"after:STAGE"``: between stages), and re-run (the same command): the final outputs compared, and the
    re-run's stage lines checked against the markers present at the kill: every complete stage skipped (its
    marker untouched), every other stage run or resumed."""
    cfg = root / "pipeline" / "config.json"
    cfg.parent.mkdir(parents=True, exist_ok=True)
    cfg.write_text(json.dumps(PIPE_TINY if config is None else config))
    straight = root / "pipeline" / "straight"
    total, _ = _timed("cli", _cli_config(root / "pipeline" / "straight.json", _pipe_argv(scene, straight, cfg)),
                      "pipeline (uninterrupted)")
    print(f"[crash_resume] pipeline: uninterrupted run {total:.1f} s", file=sys.stderr, flush=True)
    rows = []
    for i, pt in enumerate(points):
        run = root / "pipeline" / f"kill{i}"
        ccfg = _cli_config(root / "pipeline" / f"kill{i}.json", _pipe_argv(scene, run, cfg))
        if isinstance(pt, str):  # after:STAGE
            stage = pt.split(":", 1)[1]
            ready, delay = (lambda s=stage, r=run: (r / "stages" / f"{s}.json").is_file()), 0.0
        else:
            ready, delay = (lambda: True), pt * total
        killed, _ = _wait_kill(_start("cli", ccfg, resume=False), ready, delay)
        done = _markers(run)
        started = sorted(p.name[:-len(".started.json")] for p in (run / "stages").glob("*.started.json")) \
            if (run / "stages").is_dir() else []
        err = _finish(_start("cli", ccfg, resume=False), "pipeline re-run after a kill")
        ev = {st: what for (tag, st), what in _stage_events(err).items() if tag == "pipeline"}
        checks = _stage_checks(done, _markers(run), ev)
        row = {"stage": "pipeline", "kill": pt if isinstance(pt, str) else f"{pt:.2f} of the run",
               "delay_s": round(delay, 3), "killed": killed, **checks,
               "started_at_kill": started, "rerun": ev,
               "temp_files_left": sorted(str(p.relative_to(run)) for p in run.rglob("*.tmp*")),
               **compare_pipeline(straight, run)}
        row["identical"] = row["identical"] and not (checks["rerun_finished"] or checks["skipped_unfinished"]
                                                     or checks["markers_missing_after"])
        rows.append(row)
        print(f"[crash_resume] pipeline kill {i} ({row['kill']}): killed={killed}, complete {checks['complete_at_kill']}, "
              f"started {started}; re-run {ev}; identical={row['identical']} {row['differences'][:2]}",
              file=sys.stderr, flush=True)
    return rows


# ----------------------------------------------------------------------------------------------
# select and the sweep: run as the CLI, killed at a random time (the sweep also between stages)

#: ``fastunc select`` on the render stage's uninterrupted views with the scr stage's uninterrupted net (both made if
#: missing): 5 of 24 views, nothing pruned by the tiny fit's noisy variances, one torch thread
SELECT_ARGS = ["-k", 5, "--min-reliable-fraction", 0, "--max-depth-var", 10, "--max-color-var", 10,
               "--pixel-thresholds", 10, 10, 0, "--threads", 1]
#: selection.json keys left out of the comparison (the selection's wall time)
SELECT_VOLATILE = ("seconds",)
#: the sweep: the pipeline of :data:`PIPE_TINY` on the pipeline scene with this many seeds, serially
SWEEP_SEEDS = 2


def select_setup(scene: Path, root: Path) -> tuple[Path, Path]:
    """The render folder and the E-SCRNet the select kills use: the render and scr stages' uninterrupted runs."""
    render, scr = root / "render" / "straight", root / "scr" / "straight"
    if not (render / "summary.json").is_file():
        fit_run, poses = render_setup(scene, root)
        _finish(_start("cli", _cli_config(root / "render" / "straight.json", _render_argv(fit_run, poses, render)),
                       resume=False), "render for select")
    if not (scr / "checkpoint.pt").is_file():
        _finish(_start("scr", _config("scr", scene, scr), resume=False), "scr for select")
    return render, scr


def compare_select(a: Path, b: Path) -> dict:
    """Two select outputs: selection.json without :data:`SELECT_VOLATILE` (output paths replaced), the CSV and
    the figure byte for byte."""
    diffs = [d for d in [_json_difference(a, b, "selection.json", SELECT_VOLATILE)] if d]
    for name in ("selection.csv", "selection.png"):
        if (a / name).is_file() != (b / name).is_file():
            diffs.append(f"{name}: only in {'straight' if (a / name).is_file() else 'resumed'}")
        elif (a / name).is_file() and (a / name).read_bytes() != (b / name).read_bytes():
            diffs.append(f"{name}: differs")
    selected = json.loads((b / "selection.json").read_text())["selected_frames"]
    return {"identical": not diffs, "differences": diffs[:10], "selected": len(selected)}


def run_select_kills(scene: Path, root: Path, fractions: list[float]) -> list[dict]:
    """``fastunc select`` uninterrupted, then per kill point a fresh one SIGKILLed ``fraction`` of the uninterrupted
    run's time in (its start-up included), run again (the same command), compared."""
    render, scr = select_setup(scene, root)
    argv = lambda out: ["select", render, "--scr", scr, *SELECT_ARGS, "--out", out / "selection.json"]  # noqa: E731
    straight = root / "select" / "straight"
    total, _ = _timed("cli", _cli_config(root / "select" / "straight.json", argv(straight)), "select (uninterrupted)")
    print(f"[crash_resume] select: uninterrupted run {total:.1f} s", file=sys.stderr, flush=True)
    if not json.loads((straight / "selection.json").read_text())["selected_frames"]:
        raise RuntimeError(f"{straight}: the uninterrupted select kept no view (no figure): nothing worth comparing")
    rows = []
    for i, f in enumerate(fractions):
        out = root / "select" / f"kill{i}"
        cfg = _cli_config(root / "select" / f"kill{i}.json", argv(out))
        killed, _ = _wait_kill(_start("cli", cfg, resume=False), lambda: True, f * total)
        written = sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) if out.is_dir() else []
        at_kill = sorted(p.name for p in out.glob(".*.tmp")) if out.is_dir() else []
        _finish(_start("cli", cfg, resume=False), "select re-run after a kill")
        row = {"stage": "select", "delay_s": round(f * total, 3), "killed": killed, "written_at_kill": written,
               "temps_at_kill": at_kill, "temp_files_left": sorted(p.name for p in out.glob(".*.tmp")),
               **compare_select(straight, out)}
        rows.append(row)
        print(f"[crash_resume] select kill {i}: +{row['delay_s']:.2f} s, killed={killed} with {written or 'nothing'} "
              f"written, identical={row['identical']} {row['differences'][:2]}", file=sys.stderr, flush=True)
    return rows


def run_sweep_kills(scene: Path, root: Path, points: list) -> list[dict]:
    """``fastunc sweep SCENE --seeds SWEEP_SEEDS --engine serial`` (:data:`PIPE_TINY`) uninterrupted, then per kill
    point a fresh sweep SIGKILLed a fraction of the uninterrupted run's time in or right after a seed's stage marker
    appeared (``"after:sSEED/STAGE"``), and run again: sweep.json (without timings) and every seed's pipeline
    outputs compared (:func:`compare_pipeline`), and per seed folder the re-run's stage lines checked against the
    markers at the kill (:func:`_stage_checks`)."""
    cfg = root / "sweep" / "config.json"
    cfg.parent.mkdir(parents=True, exist_ok=True)
    cfg.write_text(json.dumps(PIPE_TINY))
    argv = lambda out: ["sweep", scene, "--seeds", SWEEP_SEEDS, "--out", out, "--engine", "serial",  # noqa: E731
                        "--config", cfg]
    seeds = [f"s{k}" for k in range(SWEEP_SEEDS)]
    straight = root / "sweep" / "straight"
    total, _ = _timed("cli", _cli_config(root / "sweep" / "straight.json", argv(straight)), "sweep (uninterrupted)")
    print(f"[crash_resume] sweep: uninterrupted run {total:.1f} s", file=sys.stderr, flush=True)
    rows = []
    for i, pt in enumerate(points):
        out = root / "sweep" / f"kill{i}"
        ccfg = _cli_config(root / "sweep" / f"kill{i}.json", argv(out))
        if isinstance(pt, str):  # after:sSEED/STAGE
            seed, stage = pt.split(":", 1)[1].split("/")
            ready, delay = (lambda s=seed, st=stage, o=out: (o / scene.name / s / "stages" / f"{st}.json").is_file()), 0.0
        else:
            ready, delay = (lambda: True), pt * total
        killed, _ = _wait_kill(_start("cli", ccfg, resume=False), ready, delay)
        done = {s: _markers(out / scene.name / s) for s in seeds}
        ev = _stage_events(_finish(_start("cli", ccfg, resume=False), "sweep re-run after a kill"))
        checks = {s: _stage_checks(done[s], _markers(out / scene.name / s),
                                   {st: w for (tag, st), w in ev.items() if tag == f"{scene.name}/{s}"}) for s in seeds}
        diffs = [d for d in [_json_difference(straight, out, "sweep.json", REPORT_VOLATILE)] if d]
        for s in seeds:
            c = compare_pipeline(straight / scene.name / s, out / scene.name / s)
            diffs += [f"{s}/{x}" for x in c["differences"]]
            diffs += [f"{s}: {k} {v}" for k, v in checks[s].items() if k != "complete_at_kill" and v]
        row = {"stage": "sweep", "kill": pt if isinstance(pt, str) else f"{pt:.2f} of the run",
               "delay_s": round(delay, 3), "killed": killed,
               "complete_at_kill": [f"{s}/{st}" for s in seeds for st in checks[s]["complete_at_kill"]],
               "checks": checks, "identical": not diffs, "differences": diffs[:10],
               "temp_files_left": sorted(str(p.relative_to(out)) for p in out.rglob("*.tmp*"))}
        rows.append(row)
        print(f"[crash_resume] sweep kill {i} ({row['kill']}): killed={killed}, complete "
              f"{len(row['complete_at_kill'])} stages; identical={row['identical']} {diffs[:2]}", file=sys.stderr,
              flush=True)
    return rows


def _at_kill(r: dict) -> str:
    if r["stage"] == "render":
        return f"{r['views_at_kill']}/{r['views']} views written"
    if r["stage"] == "pipeline":
        return f"complete: {','.join(r['complete_at_kill']) or '-'}; started: {','.join(r['started_at_kill']) or '-'}"
    if r["stage"] == "sweep":
        return f"{len(r['complete_at_kill'])} of {SWEEP_SEEDS * len(PIPE_ORDER)} stages complete"
    if r["stage"] == "select":
        return f"written: {','.join(r['written_at_kill']) or '-'}"
    return f"checkpoint step {r['checkpoint_step_at_kill']} (final {r['final_step']})"


def _point(r: dict) -> str:
    if r["stage"] in ("pipeline", "sweep") and r["kill"].startswith("after:"):
        return f"when the {r['kill'][6:]} marker appeared"
    if r["stage"] in ("pipeline", "sweep"):
        return f"{r['delay_s']} s in ({r['kill']})"
    if r["stage"] == "select":
        return f"{r['delay_s']} s in"
    if r["stage"] == "render":
        return f"{r['delay_s']} s after the 1st view"
    return f"{r['delay_s']} s after the 1st checkpoint"


def _compared(r: dict) -> str:
    if r["stage"] == "render":
        return f"{r['files_compared']} frame files + summary.json"
    if r["stage"] == "pipeline":
        ran = ",".join(s for s in PIPE_ORDER if r["rerun"].get(s) in ("ran", "resumed"))
        return f"{r['json_files']} JSON + {r['poses_files']} poses.txt; re-run ran {ran or '-'}"
    if r["stage"] == "sweep":
        return f"sweep.json + {SWEEP_SEEDS} pipelines' reports, selections, poses; stage markers"
    if r["stage"] == "select":
        return "selection.json, .csv, .png"
    return f"{r['tensors']} tensors"


def table(rows: list[dict]) -> str:
    """The Markdown table of a report's rows: one per kill point, then one per stage."""
    out = ["| stage | kill point | killed | state at the kill | compared | identical |", "|---|---|---|---|---|---|"]
    for r in rows:
        why = "" if r["identical"] else " (" + "; ".join(
            r.get("differences", [])[:2] + [f"{k}: {r[k]}" for k in ("rerun_finished", "skipped_unfinished",
                                                                      "markers_missing_after") if r.get(k)]
            + ([f"worst {r['worst']} {r['max_abs_diff']:.2e}"] if r.get("worst") else [])) + ")"
        out.append(f"| {r['stage']} | {_point(r)} | {r['killed']} | {_at_kill(r)} | {_compared(r)} | "
                   f"{r['identical']}{why} |")
    out += ["", "| stage | kill points | killed mid-run | identical |", "|---|---|---|---|"]
    for st in dict.fromkeys(r["stage"] for r in rows):
        rs = [r for r in rows if r["stage"] == st]
        out.append(f"| {st} | {len(rs)} | {sum(r['killed'] for r in rs)} | {sum(r['identical'] for r in rs)} of "
                   f"{len(rs)} |")
    return "\n".join(out)


def _pipeline_scene(root: Path) -> Path:
    """The pipeline's and the sweep's scene: 64 x 48, 12 training frames (made once under ``root``)."""
    pscene = root / "pipeline_scene"
    if not (pscene / "scene.json").is_file():
        from fastunc.demo_scene import make_demo_scene

        make_demo_scene(pscene, width=64, height=48, n_train=12, n_test=3, supersample=1)
    return pscene


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--child", nargs=2, metavar=("STAGE", "CONFIG"), help=argparse.SUPPRESS)
    ap.add_argument("--resume", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--stages", default=",".join(STAGE_NAMES),
                    help=f"comma-separated: {', '.join(STAGE_NAMES)} (default all)")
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
    bad = sorted(set(stages) - set(STAGE_NAMES))
    if bad or not stages:
        ap.error(f"--stages: unknown stage(s) {bad}; choose from {', '.join(STAGE_NAMES)}")
    if args.kills < 1 or args.window < 0:
        ap.error("--kills must be >= 1 and --window >= 0")
    root = Path(args.out)
    scene = Path(args.scene) if args.scene else root / "scene"
    if not args.scene and not (scene / "scene.json").is_file():
        from fastunc.demo_scene import make_demo_scene

        make_demo_scene(scene, width=40, height=30, n_train=16, n_test=3, supersample=1)
    rng = random.Random(args.seed)
    rows = []
    for st in stages:
        if st in ("fit", "scr", "finetune"):
            rows += run_stage(st, scene, root, [rng.uniform(0.0, args.window) for _ in range(args.kills)])
        elif st == "render":
            rows += run_render(scene, root, [rng.uniform(0.0, 0.9) for _ in range(args.kills)])
        elif st == "select":
            # (its first half is Python's and torch's start-up: kills there find nothing written)
            rows += run_select_kills(scene, root, [rng.uniform(0.5, 1.0) for _ in range(args.kills)])
        elif st == "sweep":  # half between stages (right after a seed's marker), half at a random time
            pts = [f"after:s{rng.randrange(SWEEP_SEEDS)}/{rng.choice(PIPE_ORDER)}" if i % 2 == 0
                   else rng.uniform(0.0, 1.0) for i in range(args.kills)]
            rows += run_sweep_kills(_pipeline_scene(root), root, pts)
        else:  # half between stages (right after a marker), half at a random time
            pts = [f"after:{rng.choice(PIPE_ORDER)}" if i % 2 == 0 else rng.uniform(0.0, 1.0)
                   for i in range(args.kills)]
            rows += run_pipeline_kills(_pipeline_scene(root), root, pts, PIPE_SCRIPT)
    from fastunc.bench import machine_info

    report = {"machine": machine_info(), "seed": args.seed, "window_s": args.window, "scene": str(scene),
              "fit_config": FIT_TINY, "scr_config": SCR_TINY, "finetune_config": FT_TINY, "render_config": RENDER_TINY,
              "pipeline_config": PIPE_SCRIPT, "select_args": SELECT_ARGS, "sweep_seeds": SWEEP_SEEDS,
              "sweep_config": PIPE_TINY, "stages": stages, "kills": args.kills, "rows": rows,
              "all_identical": all(r["identical"] and not r["temp_files_left"] for r in rows)}
    path = Path(args.json or root / "crash_resume.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n")
    print(table(rows))
    print(f"-> {path}")
    return 0 if report["all_identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
