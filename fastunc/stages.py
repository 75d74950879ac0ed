"""The pipeline's stage graph: the stages, their configs, the resume rules, and the demo's settings.

The drivers sit above this module: :mod:`fastunc.pipeline` (``fastunc pipeline`` / ``demo``: the stages
serially or side by side) and :mod:`fastunc.sweep` (many runs, local processes or Ray), both through
the units of work of :mod:`fastunc.units`; the report is :mod:`fastunc.report`'s.

Stages (paper Sec. III and IV), each writing into the run folder ``RUN``::

    fit         U-NeRF on every K-th real training frame           RUN/fit/          (fastunc.fit)
    candidates  candidate novel-view poses                         RUN/candidates.txt (fastunc.candidates)
    render      RGB-D + colour/depth uncertainty per candidate     RUN/render/       (fastunc.render_views)
    scr         E-SCRNet on the real frames                        RUN/scr/          (fastunc.scr_train)
    select      prune by render uncertainty, keep k by epistemic   RUN/select/       (fastunc.select)
    finetune    E-SCRNet from RUN/scr on real ∪ selected (κ)       RUN/finetune/     (fastunc.scr_train)
    control     the same finetuning on the real frames only        RUN/control/      (``control = false``: off)
    localize    RANSAC-PnP on the test split, every net            RUN/localize/{real,finetuned,control}/

then ``RUN/report.md``, ``RUN/report.json`` and ``RUN/figures/`` (:mod:`fastunc.report`: the selected
views with their uncertainty maps, error CDFs of the nets, the finetuned net's trajectory), with each
stage's wall time.  The report is rewritten on every invocation (it is cheap).  The control run has as many
extra steps as the finetuning, so the table separates what the selected views bring from what more
training brings.

Resuming.  A stage is *complete* when its marker ``RUN/stages/<stage>.json`` exists; the marker is
written atomically after all of the stage's outputs (which are themselves written atomically by the
stage modules), so an interrupted stage never looks complete.  On a re-run a complete stage is
skipped unless (a) its settings changed (the marker records them: the stage's config section and the
top-level values it uses; ``threads`` is left out: it changes the speed, and the rounding of torch's
reductions, not what is computed), (b) a stage it
depends on ran in this invocation, or (c) ``redo`` names it; then its outputs are removed and it
runs again.  The marker also records the stage's whole config as it ran, defaults included: a stage
skipped although this version's defaults differ (an upgrade changed one) says which, and that
``--redo STAGE`` runs it with them; it is not re-run unasked.  An interrupted stage (``stages/<stage>.started.json`` without the marker, same settings) continues from its own checkpoints: fit and SCR training resume
from ``checkpoint.pt``, rendering skips complete views.  Dependencies: candidates ← fit;
render ← fit, candidates; select ← render, scr; finetune ← scr, select; control ← scr;
localize ← scr, finetune, control.

Configuration (``--config FILE``, JSON or TOML like ``fastunc fit --config``): top-level ``scene``,
``every``, ``k``, ``downscale``, ``control`` and one table per stage, holding fields of that stage's config
(``[fit]`` = :class:`fastunc.fit.FitConfig` with ``[fit.field]`` / ``[fit.march]``,
``[candidates]`` = :class:`~fastunc.candidates.CandidateConfig`, ``[render]`` =
:class:`~fastunc.render_views.RenderConfig` (``[render.march]``), ``[scr]`` and ``[finetune]`` =
:class:`~fastunc.scr_train.TrainConfig` (finetune starts from the ``[scr]`` values), ``[select]`` =
:class:`~fastunc.select.SelectConfig`, ``[localize]`` = :class:`~fastunc.localizer.LocalizeConfig`).
Paths and the fields the pipeline sets itself (scene, out, every, downscale, extra, init, ...) are
refused in the tables.  Command-line flags override the file.  Unless set, the candidate count is
``2 k``, finetuning (and the control) takes half the ``[scr]`` steps, and the selection's pixel
thresholds are the finetune stage's (so "reliable" means the same in both).

:data:`DEMO_SETTINGS` are ``fastunc demo``'s settings over these defaults (:func:`fastunc.pipeline.run_demo`).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

from .config import check_fields
from .io import atomic_write_json, read_json, remove_stale_temps

__all__ = ["PipelineConfig", "STAGES", "OUTPUTS", "SECTIONS", "NETS", "STAGE_FUNCS", "DEMO_SETTINGS", "stage_configs",
           "prepare_run", "run_stage", "marker_path", "read_marker", "ensure_demo_scene", "file_config", "cli_settings",
           "say"]

#: Stage name -> the stages whose outputs it reads, in running order.
STAGES: dict[str, tuple[str, ...]] = {
    "fit": (),
    "candidates": ("fit",),
    "render": ("fit", "candidates"),
    "scr": (),
    "select": ("render", "scr"),
    "finetune": ("scr", "select"),
    "control": ("scr",),
    "localize": ("scr", "finetune", "control"),
}
#: Outputs of each stage relative to RUN (removed before a stale stage runs again).
OUTPUTS: dict[str, tuple[str, ...]] = {
    "fit": ("fit",), "candidates": ("candidates.txt", "candidates.json"), "render": ("render",),
    "scr": ("scr",), "select": ("select",), "finetune": ("finetune",), "control": ("control",),
    "localize": ("localize",),
}
#: The per-stage tables of a config (``control`` has none: it takes ``[scr]`` and ``[finetune]``).
SECTIONS = ("fit", "candidates", "render", "scr", "select", "finetune", "localize")
#: Fields a stage table may not set: the pipeline sets them (paths, the few-view setting, chaining).
_FORBIDDEN = {
    "fit": ("scene", "out", "every", "downscale"),
    "candidates": (),
    "render": ("run", "candidates", "split", "out", "force"),
    "scr": ("scene", "out", "every", "downscale", "extra", "init", "resume"),
    "select": ("render_dir", "scr_run", "out", "k"),
    "finetune": ("scene", "out", "every", "downscale", "extra", "init", "resume"),
    "localize": ("run", "scene", "out"),
}
#: Top-level settings each stage depends on (with its own table; select also reads [finetune]).
_USES = {"fit": ("scene", "every", "downscale"), "candidates": ("k",), "render": (),
         "scr": ("scene", "every", "downscale"), "select": ("k",), "finetune": ("scene", "every", "downscale"),
         "control": ("scene", "every", "downscale", "control"), "localize": ("scene", "control")}
_SECTIONS_USED = {"select": ("select", "finetune"), "finetune": ("scr", "finetune"), "control": ("scr", "finetune")}
#: Localized nets: name under RUN/localize -> (its run folder, row label in the report).
NETS = {"real": ("scr", "E-SCRNet"), "control": ("control", "E-SCRNet finetuned, real only"),
        "finetuned": ("finetune", "E-SCRNet finetuned")}


@dataclass
class PipelineConfig:
    """``fastunc pipeline``: top-level settings and one dict of stage-config fields per stage."""

    scene: str = ""  # scene folder (anything fastunc.scene.load_scene reads)
    out: str = "runs/pipeline"  # run folder
    every: int = 4  # few-view setting: every K-th frame of the training split (U-NeRF and E-SCRNet)
    k: int = 100  # rendered views to select (paper: 100 for 7-Scenes)
    downscale: int = 1  # image downscale of U-NeRF and E-SCRNet (renders are at the fit's resolution)
    control: bool = True  # also finetune on the real frames only, same settings (the extra steps' share)
    fit: dict = field(default_factory=dict)  # FitConfig fields
    candidates: dict = field(default_factory=dict)  # CandidateConfig fields (n defaults to 2 k)
    render: dict = field(default_factory=dict)  # RenderConfig fields
    scr: dict = field(default_factory=dict)  # TrainConfig fields, E-SCRNet on the real frames
    select: dict = field(default_factory=dict)  # SelectConfig fields
    finetune: dict = field(default_factory=dict)  # TrainConfig fields over [scr]'s, finetuning
    localize: dict = field(default_factory=dict)  # LocalizeConfig fields

    @classmethod
    def from_dict(cls, d: dict, where: str = "config") -> "PipelineConfig":
        """Build from a (partial) dict; unknown keys and wrong types raise ValueError naming them."""
        kwargs = check_fields(cls, copy.deepcopy(d), where)
        for s in SECTIONS:  # each table against its stage's config class: a wrong type names file, table and key
            if s in kwargs:
                check_fields(table_classes()[s], kwargs[s], where, f"[{s}] ")
        return cls(**kwargs)

    def merged(self, other: dict) -> "PipelineConfig":
        """A copy with ``other``'s top-level values and table entries laid over this one's (nested tables, such
        as ``fit.march``, entry by entry too)."""
        def lay(base, top):
            if not (isinstance(base, dict) and isinstance(top, dict)):
                return top
            return {**base, **{k: lay(base.get(k), v) for k, v in top.items()}}

        d = asdict(self)
        for k, v in other.items():
            d[k] = lay(d[k], v) if k in SECTIONS else v
        return PipelineConfig.from_dict(d)

    def validate(self) -> "PipelineConfig":
        if not self.scene:
            raise ValueError("pipeline: no scene given")
        for name in ("every", "k", "downscale"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"{name}: must be a positive integer, got {getattr(self, name)}")
        stage_configs(self)  # every table builds
        return self


# ----------------------------------------------------------------------------------------------
# stage configs


def table_classes() -> dict:
    """The config class each stage table of :class:`PipelineConfig` holds fields of."""
    from .candidates import CandidateConfig
    from .fit import FitConfig
    from .localizer import LocalizeConfig
    from .render_views import RenderConfig
    from .scr_train import TrainConfig
    from .select import SelectConfig

    return {"fit": FitConfig, "candidates": CandidateConfig, "render": RenderConfig, "scr": TrainConfig,
            "select": SelectConfig, "finetune": TrainConfig, "localize": LocalizeConfig}


def _fields(cls, d: dict, where: str, forbidden: tuple[str, ...]) -> dict:
    set_here = sorted(set(d) & set(forbidden))
    if set_here:
        raise ValueError(f"{where}: {set_here} are set by the pipeline (use the top-level options)")
    return check_fields(cls, d, where)


def stage_configs(cfg: PipelineConfig) -> dict:
    """The config object of every stage, with the pipeline's paths and chaining filled in."""
    from .candidates import CandidateConfig
    from .fit import FitConfig
    from .localizer import LocalizeConfig
    from .render_views import RenderConfig
    from .scr_train import TrainConfig
    from .select import SelectConfig
    from .unerf import MarchConfig

    run = Path(cfg.out)
    common = {"every": int(cfg.every), "downscale": int(cfg.downscale)}
    d = _fields(FitConfig, cfg.fit, "[fit]", _FORBIDDEN["fit"])
    fit = FitConfig.from_dict({**d, "scene": cfg.scene, "out": str(run / "fit"), **common}, where="[fit]").validate()
    d = _fields(CandidateConfig, cfg.candidates, "[candidates]", ())
    cand = CandidateConfig(**{"n": 2 * int(cfg.k), **d}).validate()
    d = _fields(RenderConfig, cfg.render, "[render]", _FORBIDDEN["render"])
    if isinstance(d.get("march"), dict):
        d["march"] = MarchConfig(**d["march"])
    if d.get("depth_range") is not None:
        d["depth_range"] = tuple(d["depth_range"])
    render = RenderConfig(run=str(run / "fit"), candidates=str(run / "candidates.txt"), out=str(run / "render"),
                          **d).validate()
    scr_d = _fields(TrainConfig, cfg.scr, "[scr]", _FORBIDDEN["scr"])
    scr = TrainConfig(scene=cfg.scene, out=str(run / "scr"), **common, **scr_d)
    # from a trained net: one cycle, and its whole cosine cap even where [scr] stops on its plateau: on the demo (3 seeds,
    # one base) plateau-stopped arms ran 455-630 of 700 steps and lost ~5 points in both arms (control 67.5 vs
    # 73.3 %, views 75.8 vs 80.8 %) with a noisier comparison (+8.3 ± 13.3 vs +7.5 ± 2.0): docs/RESULTS.md
    ft_d = {"steps": max(1, scr.steps // 2), "l1_warmup": 0.0, "restart": 0.0, "stop": "cap",
            **_fields(TrainConfig, cfg.finetune, "[finetune]", _FORBIDDEN["finetune"])}
    sel_file = run / "select" / "selection.json"
    finetune = TrainConfig(**{**scr_d, **ft_d}, scene=cfg.scene, out=str(run / "finetune"), **common,
                           extra=[str(sel_file)], init=str(run / "scr"))
    control = (TrainConfig(**{**scr_d, **ft_d}, scene=cfg.scene, out=str(run / "control"), **common,
                           init=str(run / "scr")) if cfg.control else None)
    d = _fields(SelectConfig, cfg.select, "[select]", _FORBIDDEN["select"])
    d = {"pixel_max_color_var": finetune.max_color_var, "pixel_max_depth_var": finetune.max_depth_var,
         "pixel_min_opacity": finetune.min_opacity, **d}
    select = SelectConfig(render_dir=str(run / "render"), scr_run=str(run / "scr"), k=int(cfg.k),
                          out=str(sel_file), **d)
    d = _fields(LocalizeConfig, cfg.localize, "[localize]", _FORBIDDEN["localize"])
    loc = {name: LocalizeConfig(run=str(run / src), scene=cfg.scene, out=str(run / "localize" / name), **d)
           for name, (src, _) in NETS.items() if cfg.control or name != "control"}
    return {"fit": fit, "candidates": cand, "render": render, "scr": scr, "select": select, "finetune": finetune,
            "control": control, "localize": loc}


#: Stage-table fields that change how fast a stage runs, not what it computes (a thread count also moves
#: the last bits of torch's reductions: ``--deterministic`` fixes it): left out of the settings a marker
#: records, so a run resumed with another thread count skips its finished stages.
SPEED_ONLY = ("threads",)


def _settings(cfg: PipelineConfig, stage: str) -> dict:
    """What a stage's result depends on (recorded in its marker; a change re-runs the stage)."""
    top = {k: getattr(cfg, k) for k in _USES[stage]}
    if "scene" in top:
        top["scene"] = str(Path(cfg.scene).resolve())
    tables = {s: {k: v for k, v in getattr(cfg, s).items() if k not in SPEED_ONLY}
              for s in _SECTIONS_USED.get(stage, (stage,))}
    return json.loads(json.dumps({**top, **tables}))


def _resolved(config, run: Path) -> dict:
    """A stage's whole config as it runs, defaults included, flattened to ``{"field.sub": value}`` (JSON
    values), with this run's folder written ``RUN`` (a copied run compares equal) and the
    :data:`SPEED_ONLY` fields left out.  ``config``: the stage's dataclass, or a dict of them (localize)."""
    def plain(c):
        if dataclasses.is_dataclass(c):
            return {f.name: plain(getattr(c, f.name)) for f in dataclasses.fields(c)}
        return {k: plain(v) for k, v in c.items()} if isinstance(c, dict) else c

    text = json.dumps(plain(config), default=str)
    for prefix in {str(run.resolve()), str(run)}:
        text = text.replace(json.dumps(prefix)[1:-1], "RUN")
    flat: dict = {}

    def walk(d, key):
        if isinstance(d, dict) and d:
            for k, v in d.items():
                walk(v, f"{key}.{k}" if key else k)
        elif key.rsplit(".", 1)[-1] not in SPEED_ONLY:
            flat[key] = d
    walk(json.loads(text), "")
    return flat


def _defaults_changed(marker: dict, resolved: dict) -> list[str]:
    """Fields whose value in ``resolved`` (this code's) differs from the one a marker recorded when its stage
    ran: a default that changed since (the stage's settings, its config table, did not).  Only fields both
    know are compared: a field added since defaults to what the code did before it (e.g. render's
    ``appearance``), one removed since has no value here.  [] for a marker from before markers recorded it."""
    then = marker.get("resolved")
    if not isinstance(then, dict):
        return []
    return sorted(k for k in set(then) & set(resolved) if then[k] != resolved[k])


# ----------------------------------------------------------------------------------------------
# stages: each takes (stage config, run folder) and returns a small JSON-able summary


def _stage_fit(fc, run: Path) -> dict:
    from .fit import fit

    s = fit(fc, resume=(run / "fit" / "checkpoint.pt").is_file())
    return {"iters": s["iters"], "train_seconds": s["train_seconds"], "train_frames": s["train_frames"],
            "image_hw": s["image_hw"], "psnr": s["final"].get("psnr"), "depth_mae_m": s["final"].get("depth_mae_m"),
            "appearance": fc.appearance, "pose_refinement": s.get("pose_refinement")}


def _stage_candidates(cc, run: Path) -> dict:
    from .candidates import run_candidates

    cands, _ = run_candidates(run / "fit", cc, out=run / "candidates.txt")
    return {"n": len(cands.names), "proposals": cands.proposals, "rejected": cands.rejected}


def _stage_render(rc, run: Path) -> dict:
    from .render_views import render_views

    return render_views(rc)["aggregate"]


def _train(tc) -> dict:
    from .localizer import learning_curve_point
    from .scr_predict import load_checkpoint
    from .scr_train import cycles, run_train

    tc = dataclasses.replace(tc, resume=(Path(tc.out) / "checkpoint.pt").is_file())
    run_train(tc, curve_point=learning_curve_point)  # RUN/<stage>/curve.jsonl, as `fastunc scr train` writes it
    _, ck = load_checkpoint(tc.out)
    ran = dataclasses.replace(tc, restarts=ck["train_config"].get("restarts", 1))  # as resolved (older runs: 1)
    return {"steps": int(ck["step"]), "cycles": cycles(ran), "train_seconds": float(ck["train_seconds"]),
            "n_views": int(ck["n_views"]), "n_real": int(ck["n_real"]), "resumed": tc.resume,
            "stop": ck.get("stop"), "val_frames": len(ck.get("val_frames") or [])}  # why it stopped (scr_schedule)


def _stage_train(tc, run: Path) -> dict:  # scr and finetune
    return _train(tc)


def _stage_select(sc, run: Path) -> dict:
    from .select import run_select

    res = run_select(sc)
    return {"counts": res["counts"], "score_range": res["score_range"], "selected_frames": res["selected_frames"]}


def _stage_control(tc, run: Path) -> dict:
    return _train(tc) if tc is not None else {"disabled": True}


def _stage_localize(lcs: dict, run: Path) -> dict:
    from .localize import query_frames, run_localize
    from .scr_predict import load_checkpoint

    first = next(iter(lcs.values()))
    frames = query_frames(first, load_checkpoint(first.run)[1])
    return {name: run_localize(lc, frames=frames)["summary"] for name, lc in lcs.items()}


def _remove_stale_temps(run: Path, stage: str) -> None:
    """Before an interrupted stage resumes: the temporary files its killed writes left in its outputs and in
    ``RUN/stages`` (:func:`fastunc.io.remove_stale_temps`, every folder under each output)."""
    folders = [run / "stages"]
    for name in OUTPUTS[stage]:
        p = run / name
        folders += [p, *(q for q in p.rglob("*") if q.is_dir())] if p.is_dir() else [p.parent]
    for d in folders:
        remove_stale_temps(d)


#: Stage name -> function, looked up when the stage runs (tests replace entries).
STAGE_FUNCS: dict[str, Callable] = {
    "fit": _stage_fit, "candidates": _stage_candidates, "render": _stage_render, "scr": _stage_train,
    "select": _stage_select, "finetune": _stage_train, "control": _stage_control, "localize": _stage_localize,
}


# ----------------------------------------------------------------------------------------------
# markers and the runner


def marker_path(run: Path, stage: str, started: bool = False) -> Path:
    """``RUN/stages/STAGE.json``, the marker of a complete stage (``STAGE.started.json``: one that started)."""
    return run / "stages" / (f"{stage}.started.json" if started else f"{stage}.json")


def read_marker(path: Path) -> dict | None:
    """A marker's contents; None if it is missing or unreadable (a stage that is not complete)."""
    try:
        return read_json(path)
    except (FileNotFoundError, ValueError):
        return None


def _remove_outputs(run: Path, stage: str) -> None:
    for rel in OUTPUTS[stage]:
        p = run / rel
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def say(msg: str) -> None:
    """The pipeline's default progress line: ``[pipeline] MSG`` on stderr."""
    print(f"[pipeline] {msg}", file=sys.stderr, flush=True)


def prepare_run(cfg: PipelineConfig, redo: tuple[str, ...] = ()) -> Path:
    """Validate ``cfg`` and ``redo``, make the run folder and write ``RUN/pipeline.json``; returns RUN."""
    cfg.validate()
    bad = sorted(set(redo) - set(STAGES))
    if bad:
        raise ValueError(f"redo: unknown stage(s) {bad}; stages are {list(STAGES)}")
    run = Path(cfg.out)
    if run.is_dir() and any(run.iterdir()) and not ((run / "pipeline.json").is_file() or (run / "stages").is_dir()):
        # stale stage outputs are removed: never do that in a folder the pipeline did not make
        raise ValueError(f"{run}: exists, is not empty and is not a pipeline run folder; choose another --out")
    run.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run / "pipeline.json", asdict(cfg))
    return run


def run_stage(cfg: PipelineConfig, stage: str, *, configs: dict | None = None, ran=(), redo: tuple[str, ...] = (),
              progress: Callable[[str], None] = say, invocation: str | None = None) -> bool:
    """Run one stage of a prepared run folder (:func:`prepare_run`) unless it is complete; True if it ran.

    The rules are the module docstring's (markers, settings, dependencies that ran, ``redo``).  This is
    what :func:`fastunc.pipeline.run_pipeline` calls per stage, and what :func:`fastunc.units.pipeline_units`
    makes one unit of.

    Args:
        cfg: the pipeline config.
        stage: a name of :data:`STAGES`.
        configs: ``stage_configs(cfg)`` if already built.
        ran: stages that ran earlier in this invocation (a stage whose dependency ran runs again).
        redo: stages to run again even if complete.
        progress: called with one line per stage event.
        invocation: an id of this invocation, kept in the started marker.  A stage already started in
            the same invocation (a retried task whose worker died) resumes: its dependencies that ran,
            ran before it started, and a ``redo`` was already done.
    """
    deps = STAGES[stage]
    run = Path(cfg.out)
    configs = configs if configs is not None else stage_configs(cfg)
    tag = f"{list(STAGES).index(stage) + 1}/{len(STAGES)} {stage}"
    settings = _settings(cfg, stage)
    done = read_marker(marker_path(run, stage))
    started = read_marker(marker_path(run, stage, started=True))
    again = invocation is not None and started is not None and started.get("invocation") == invocation
    why = None
    if stage in redo and not again:
        why = "asked to redo"
    elif any(d in ran for d in deps) and not again:
        why = f"{', '.join(d for d in deps if d in ran)} ran again"
    elif done is not None and done.get("settings") != settings:
        why = "settings changed"
    resolved = _resolved(configs[stage], run)
    if done is not None and why is None:
        changed = _defaults_changed(done, resolved)
        note = ""
        if changed:
            shown = ", ".join(f"{k} {done['resolved'].get(k)!r} -> {resolved.get(k)!r}" for k in changed[:4])
            note = (f"; this version's defaults differ from those it ran with ({shown}"
                    f"{', ...' if len(changed) > 4 else ''}): --redo {stage} runs it with them")
        progress(f"{tag}: complete, skipped ({done.get('seconds', math.nan):.1f} s when it ran){note}")
        return False
    if why is None and started is not None and started.get("settings") != settings:
        why = "settings changed since the interrupted run"
    fresh = why is not None or started is None
    if fresh:  # nothing of this stage's outputs is reused
        _remove_outputs(run, stage)
        had = done is not None or started is not None
        progress(f"{tag}: {why}: running from scratch" if had and why else f"{tag}: running")
    else:
        progress(f"{tag}: resuming the interrupted run")
        _remove_stale_temps(run, stage)
    marker_path(run, stage).unlink(missing_ok=True)
    atomic_write_json(marker_path(run, stage, started=True), {"stage": stage, "settings": settings,
                                                          **({"invocation": invocation} if invocation else {})})
    t0 = time.perf_counter()
    summary = STAGE_FUNCS[stage](configs[stage], run)
    seconds = time.perf_counter() - t0
    atomic_write_json(marker_path(run, stage), {"stage": stage, "settings": settings, "seconds": seconds,
                                            "resumed": not fresh, "finished": time.time(), "summary": summary,
                                            "resolved": resolved})
    marker_path(run, stage, started=True).unlink(missing_ok=True)
    progress(f"{tag}: done in {seconds:.1f} s")
    return True


# ----------------------------------------------------------------------------------------------
# the demo and config files

#: ``fastunc demo``: settings over the pipeline defaults, sized for about 10 minutes on two cores (measured:
#: 8.7 min on 2 Zen 3 cores with the local engine; docs/BENCHMARKS.md).
DEMO_SETTINGS: dict = {
    "every": 4,  # 30 of the 120 training frames
    "k": 16,
    # the synthetic scene's poses are exact and its exposure fixed: camera refinement and per-frame colour
    # (FitConfig's defaults, for real captures) cost it 0.8 dB and a third of the views' median gain
    # lambda_depth 0.3 and march.render_step 0.01 meet the demo fit's quality targets (32.7 dB, 1.21 cm) but
    # shrink the views' gain over the control (median -0.05 to -0.23 cm over three fits against -0.19 / -0.26 cm):
    # not taken (docs/RESULTS.md, "The depth weight and the render step")
    "fit": {"iters": 1000, "pose_refine": False, "appearance": "none"},
    "candidates": {"n": 48},
    "render": {},
    # 4 images a step (half the FLOPs of the default 8): 4000 steps put the base on its plateau (the
    # control's steps move its median by +0.03 / -0.06 / -0.13 cm over 3 seeds; 3000 or 3500 steps:
    # -0.1 to -0.5 cm) at 60 % of the FLOPs of 8 x 3000; docs/RESULTS.md, "The demo in (about) ten minutes"
    # One cycle: the demo's measurements (above and its 3-seed comparison) are of a 4000-step single cycle
    "scr": {"steps": 4000, "restart": 0.0, "batch_size": 4, "ckpt_every": 500},
    "finetune": {"lr": 5e-4, "steps": 700},  # views and control: same steps, schedule and seed
    "select": {},
    "localize": {},
}


def ensure_demo_scene(run, progress: Callable[[str], None] = say) -> bool:
    """Generate the demo scene into ``RUN/scene`` unless it is there (marker ``stages/scene.json``);
    True if it was generated."""
    from .demo_scene import make_demo_scene

    run = Path(run)
    scene = run / "scene"
    if (scene / "scene.json").is_file():
        progress("0 scene: demo scene present, reused")
        return False
    progress("0 scene: generating the demo scene")
    t0 = time.perf_counter()
    make_demo_scene(scene)
    atomic_write_json(marker_path(run, "scene"), {"stage": "scene", "seconds": time.perf_counter() - t0})
    return True


def file_config(path: str | None) -> dict:
    """The settings of a ``--config`` file (JSON or TOML: :func:`fastunc.fit.read_config_file`); {} for none."""
    from .fit import read_config_file

    return read_config_file(path) if path else {}


def cli_settings(args) -> dict:
    """The top-level settings given as the CLI's ``--every``, ``-k`` and ``--downscale`` (those not given left out)."""
    return {k: v for k, v in (("every", args.every), ("k", args.k), ("downscale", args.downscale)) if v is not None}

