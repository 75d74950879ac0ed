"""``fastunc pipeline``: end to end on a tiny demo scene (64x48, 12 training frames, a few dozen steps
everywhere), resuming after an interrupted stage without redoing finished ones, re-running what
changed settings touch, config files and bad input."""

import json

import numpy as np

import pytest

from fastunc import pipeline as pl
from fastunc import stages as sg
from fastunc.cli import main
from fastunc.pipeline import run_pipeline
from fastunc.scr_train import SPARSE_RESTARTS
from fastunc.stages import PipelineConfig

TINY = {
    "every": 3,  # 4 of 12 training frames
    "k": 3,
    "fit": {"iters": 60, "batch_rays": 1024, "grid_resolution": 48, "grid_warmup": 30, "grid_update_every": 20,
            "lr": 3e-2, "warmup_iters": 5, "lambda_depth": 1.0, "log_every": 20,
            "field": {"n_levels": 8, "log2_table_size": 14, "base_resolution": 8, "finest_resolution": 128},
            "march": {"step": 0.02, "guide_step": 0.01, "max_samples": 128}},
    "candidates": {"n": 6},
    "render": {"previews": False},
    # one torch thread: a net this small gains nothing from two, and on a busy machine two threads
    # wait on each other (measured: 4 ms vs 0.5 s per step under load)
    # the fixed schedule (the cap): these tests check the pipeline's mechanics on known step counts; the
    # plateau rule is tests/test_scr_schedule.py's
    "scr": {"steps": 40, "width": 8, "head_width": 16, "batch_size": 4, "log_every": 10, "threads": 1, "stop": "cap"},
    "finetune": {},  # half the scr steps: 20
    # a 60-step fit renders views far noisier than a real one: view-level pruning off, pixel masks kept
    "select": {"threads": 1, "max_depth_var": 10.0, "max_color_var": 10.0},
    "localize": {"iterations": 200, "threads": 1},
}


class Boom(RuntimeError):
    pass


@pytest.fixture
def scene(pipe_scene):
    return pipe_scene  # conftest.py's, shared with the other pipeline tests


def _cfg(scene, out, **over):
    return PipelineConfig.from_dict({**TINY, "scene": str(scene), "out": str(out)}).merged(over)


def _status(report):
    return {s["stage"]: s["status"] for s in report["stages"]}


def test_pipeline_end_to_end_and_resume(scene, tmp_path, monkeypatch):
    out = tmp_path / "run"
    lines = []
    real_finetune = sg.STAGE_FUNCS["finetune"]

    def interrupted(tc, run):
        raise Boom("interrupted")

    monkeypatch.setitem(sg.STAGE_FUNCS, "finetune", interrupted)
    with pytest.raises(Boom):
        run_pipeline(_cfg(scene, out), progress=lines.append)
    done = {p.stem for p in (out / "stages").glob("*.json") if not p.stem.endswith(".started")}
    assert done == {"fit", "candidates", "render", "scr", "select"}
    assert (out / "stages" / "finetune.started.json").is_file()
    fit_ckpt = out / "fit" / "checkpoint.pt"
    stamps = {p: p.stat().st_mtime_ns for p in (fit_ckpt, out / "scr" / "checkpoint.pt",
                                                out / "render" / "summary.json", out / "select" / "selection.json")}

    # a SIGKILL during one of the interrupted stage's writes would leave its temporary file: the resume clears it
    (out / "finetune").mkdir(exist_ok=True)
    stale = [out / "finetune" / ".checkpoint.pt.k1ll3d00.tmp", out / "stages" / ".finetune.json.k1ll3d00.tmp"]
    for p in stale:
        p.write_bytes(b"partial")
    keep = out / "select" / ".selection.json.k1ll3d00.tmp"  # a finished stage is not touched
    keep.write_bytes(b"partial")
    monkeypatch.setitem(sg.STAGE_FUNCS, "finetune", real_finetune)
    lines.clear()
    report = run_pipeline(_cfg(scene, out), progress=lines.append)
    assert not any(p.exists() for p in stale) and keep.exists()
    keep.unlink()
    assert _status(report) == {"fit": "skipped", "candidates": "skipped", "render": "skipped", "scr": "skipped",
                               "select": "skipped", "finetune": "ran", "control": "ran", "localize": "ran"}
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items())  # finished stages untouched
    assert any("finetune: resuming" in s for s in lines) and any("fit: complete, skipped" in s for s in lines)

    # the report: every net localized the test queries; figures; per-stage times
    assert [r["model"] for r in report["results"]] == ["E-SCRNet", "E-SCRNet finetuned, real only",
                                                       "E-SCRNet finetuned"]
    assert all(r["summary"]["n_queries"] == 3 for r in report["results"])
    assert report["selection"]["counts"]["selected"] <= 3
    assert all(s["seconds"] > 0 for s in report["stages"])
    md = (out / "report.md").read_text()
    assert "| E-SCRNet finetuned |" in md and "Wall time per stage" in md
    # the fit's defaults (real captures) are in the report: colour transforms and how far the cameras moved
    moved = json.loads((out / "fit" / "metrics.json").read_text())["pose_refinement"]
    assert "per-frame colour transform" in md and f"cameras refined: moved {moved['mean_cm']:.1f} cm" in md
    for f in ("cdf.png", "trajectory.png", "selected_views.png", "learning_curve-median.png", "learning_curve-l1.png"):
        assert (out / "figures" / f).is_file(), f
    # the method's own comparison, from the localization summaries
    by = {r["net"]: r["summary"] for r in report["results"]}
    cmp = report["comparison"]
    # (the tiny nets may fail every query: inf medians give NaN differences, which assert_equal matches)
    np.testing.assert_equal(cmp["views_minus_control_median_cm"],
                            by["finetuned"]["median_t_cm"] - by["control"]["median_t_cm"])
    np.testing.assert_equal(cmp["views_minus_control_acc10"],
                            by["finetuned"]["acc_10cm_10deg"] - by["control"]["acc_10cm_10deg"])
    np.testing.assert_equal(cmp["control_minus_base_median_cm"], by["control"]["median_t_cm"] - by["real"]["median_t_cm"])
    assert "**Views vs control**" in md and "Plateau check" in md
    assert json.loads((out / "report.json").read_text())["results"][2]["model"] == "E-SCRNet finetuned"
    ft = json.loads((out / "finetune" / "config.json").read_text())
    assert ft["extra"] == [str(out / "select" / "selection.json")] and ft["init"] == str(out / "scr")
    ctl = json.loads((out / "control" / "config.json").read_text())
    assert ctl["extra"] == [] and ctl["init"] == str(out / "scr") and ctl["steps"] == ft["steps"] == 20
    # the base trains LR cycles of 40, then warm restarts of 20 (TrainConfig.restart): 4 real frames are
    # sparse, so two of them (restarts auto: scr_train.resolve_restarts); the arms one cycle
    assert ctl["restart"] == ft["restart"] == 0.0
    assert json.loads((out / "scr" / "config.json").read_text())["restarts"] == SPARSE_RESTARTS == 2
    assert report["results"][0]["data"] == "4 real frames (40 + 20 + 20 steps)" and "(40 + 20 + 20 steps)" in md
    assert json.loads((out / "stages" / "scr.json").read_text())["summary"]["steps"] == 80
    # why each training stopped, per net, with the validation error on the frames every = 3 left out
    for net in ("real", "control", "finetuned"):
        t = report["training"][net]
        assert t["stop"]["stopped"] == "cap" and t["stop"]["rule"] == "cap" and t["val_frames"] == 8
        assert all(c["val_end"] > 0 for c in t["stop"]["cycles"])
    assert [c["end"] for c in report["training"]["real"]["stop"]["cycles"]] == [40, 60, 80]
    assert "Why each training stopped" in md and "on 8 training-split frames" in md and "| cap | cap | 80 of 80 |" in md

    # a changed localize setting re-runs localize only; redo re-runs a stage and what depends on it
    report = run_pipeline(_cfg(scene, out, localize={"iterations": 100}), progress=lines.append)
    assert [s for s, st in _status(report).items() if st == "ran"] == ["localize"]
    # other thread counts re-run nothing (they move only the last bits of torch's reductions)
    threads2 = {s: {"threads": 2} for s in ("scr", "select", "finetune")}
    report = run_pipeline(_cfg(scene, out, localize={"iterations": 100, "threads": 2}, **threads2), progress=lines.append)
    assert [s for s, st in _status(report).items() if st == "ran"] == []
    report = run_pipeline(_cfg(scene, out, localize={"iterations": 100}), redo=("select",), progress=lines.append)
    assert [s for s, st in _status(report).items() if st == "ran"] == ["select", "finetune", "localize"]
    assert fit_ckpt.stat().st_mtime_ns == stamps[fit_ckpt]
    # switching the control run off: it and localize re-run, the report has two rows
    report = run_pipeline(_cfg(scene, out, control=False, localize={"iterations": 100}), progress=lines.append)
    assert _status(report)["control"] == "off" and _status(report)["localize"] == "ran"
    assert [r["net"] for r in report["results"]] == ["real", "finetuned"]


def test_a_skipped_stage_names_the_defaults_that_changed_since_it_ran(scene, tmp_path, monkeypatch):
    """The marker records the stage's whole config; a resume under other defaults (an upgrade: here the
    config handed to the stage differs while the settings table does not) skips the stage but says which
    fields differ and how to re-run it.  A copied run folder, other threads or an old marker: no note."""
    import dataclasses
    import shutil

    from fastunc.candidates import CandidateConfig

    monkeypatch.setitem(sg.STAGE_FUNCS, "candidates", lambda cc, run: {"n": cc.n})
    cfg = _cfg(scene, tmp_path / "run")
    sg.prepare_run(cfg)
    cc = CandidateConfig(n=6, seed=3)
    assert sg.run_stage(cfg, "candidates", configs={"candidates": cc}, progress=print)
    marker = json.loads((tmp_path / "run" / "stages" / "candidates.json").read_text())
    assert marker["resolved"]["n"] == 6 and marker["resolved"]["free_fraction"] == cc.free_fraction

    def skipped(cfg, cc):
        lines = []
        assert not sg.run_stage(cfg, "candidates", configs={"candidates": cc}, progress=lines.append)
        (line,) = lines
        assert "complete, skipped" in line
        return line

    assert "defaults" not in skipped(cfg, cc)
    line = skipped(cfg, dataclasses.replace(cc, free_fraction=0.5, clearance=0.2))
    assert "free_fraction 0.3 -> 0.5" in line and "clearance 0.1 -> 0.2" in line and "--redo candidates" in line
    # a run folder copied elsewhere: its own paths are RUN in the record, so nothing differs
    shutil.copytree(tmp_path / "run", tmp_path / "copy")
    copy = _cfg(scene, tmp_path / "copy")
    m = {"candidates": {"x": str(tmp_path / "run" / "fit")}}
    assert sg._resolved(m, tmp_path / "run") == sg._resolved({"candidates": {"x": str(tmp_path / "copy" / "fit")}},
                                                             tmp_path / "copy") == {"candidates.x": "RUN/fit"}
    assert "defaults" not in skipped(copy, cc)
    # a field added since (absent from the marker) is not a changed default
    added = json.loads((tmp_path / "run" / "stages" / "candidates.json").read_text())
    assert sg._defaults_changed(added, {**added["resolved"], "new_field": 1}) == []
    assert sg._defaults_changed(added, {**added["resolved"], "n": 7}) == ["n"]
    # a thread count is speed only
    assert sg._resolved({"a": {"threads": 2, "b": 1}}, tmp_path) == {"a.b": 1}
    # a marker written before markers recorded the config
    del marker["resolved"]
    (tmp_path / "run" / "stages" / "candidates.json").write_text(json.dumps(marker))
    assert "defaults" not in skipped(cfg, dataclasses.replace(cc, free_fraction=0.5))


def test_local_engine_deterministic_repeats_the_serial_run_bit_for_bit(scene, pipe_run, tmp_path):
    # the stages side by side in child processes, each on a fixed thread count: every stage runs once,
    # the report is complete, and every trained net and every query's record equals the straight serial
    # run's (conftest.py's) bit for bit; a second run (serial) finds everything done.  (TINY's nets are too
    # small for torch to split them over threads, so here the lending engine would repeat them too; that
    # fixed_threads never lets a count follow the timing is tests/test_sweep.py's)
    import torch

    from fastunc.io import checkpoint_tensors, read_torch

    out = tmp_path / "local"
    lines = []
    report = run_pipeline(_cfg(scene, out), engine="local", deterministic=True, progress=lines.append)
    assert set(_status(report).values()) == {"ran"} and len(report["results"]) == 3
    assert all(r["summary"]["n_queries"] == 3 for r in report["results"])
    assert (out / "report.md").is_file() and (out / "figures" / "cdf.png").is_file()
    for stage in ("fit", "scr", "finetune", "control"):
        mine, ref = (checkpoint_tensors(read_torch(r / stage / "checkpoint.pt")) for r in (out, pipe_run))
        assert mine.keys() == ref.keys() and mine, stage
        for k in ref:
            assert mine[k].dtype == ref[k].dtype and torch.equal(mine[k], ref[k]), f"{stage}: {k} differs from serial"
    for net in ("real", "control", "finetuned"):  # every query's record but its time (the tiny nets may fail them all)
        mine, ref = ([{k: v for k, v in q.items() if k != "ms"} for q in json.loads((r / "localize" / net /
                                                                                   "queries.json").read_text())]
                     for r in (out, pipe_run))
        assert mine == ref and len(ref) == 3, net
    assert any("fixed threads" in s for s in lines)
    report = run_pipeline(_cfg(scene, out), progress=lambda s: None)
    assert set(_status(report).values()) == {"skipped"}
    with pytest.raises(ValueError, match="engine"):
        run_pipeline(_cfg(scene, out), engine="threads")


def test_config_errors(scene, tmp_path):
    with pytest.raises(ValueError, match="unknown option"):
        PipelineConfig.from_dict({"scene": "x", "itres": 3})
    with pytest.raises(ValueError, match=r"\[fit\].*unknown"):
        _cfg(scene, tmp_path).merged({"fit": {"itres": 3}}).validate()
    with pytest.raises(ValueError, match="set by the pipeline"):
        _cfg(scene, tmp_path).merged({"scr": {"extra": ["a"]}}).validate()
    # nested tables merge entry by entry: a user's march step keeps a preset's render step
    preset = PipelineConfig(scene="x").merged({"fit": {"lambda_depth": 0.3, "march": {"render_step": 0.01}}})
    both = preset.merged({"fit": {"march": {"step": 0.03}}})
    assert both.fit["march"] == {"step": 0.03, "render_step": 0.01} and both.fit["lambda_depth"] == 0.3
    with pytest.raises(ValueError, match="unknown option"):
        PipelineConfig(scene="x").merged({"fit": {"march": {"stepp": 0.1}}}).validate()
    with pytest.raises(ValueError, match="k"):
        _cfg(scene, tmp_path, k=0).validate()
    with pytest.raises(ValueError, match="redo"):
        run_pipeline(_cfg(scene, tmp_path), redo=("nope",))
    with pytest.raises(ValueError, match="demo"):
        pl.run_demo(str(tmp_path / "d"), config={"scene": "x"})
    (tmp_path / "mine" / "fit").mkdir(parents=True)  # somebody's folder: never cleaned by the pipeline
    with pytest.raises(ValueError, match="not a pipeline run folder"):
        run_pipeline(_cfg(scene, tmp_path / "mine"))
    assert (tmp_path / "mine" / "fit").is_dir()


def test_cli_reads_toml_config(scene, tmp_path, monkeypatch, capsys):
    seen = {}

    def fake_run(cfg, redo=(), **kw):
        seen["cfg"], seen["redo"] = cfg, redo
        return {"results": []}

    monkeypatch.setattr(pl, "run_pipeline", fake_run)
    toml = tmp_path / "p.toml"
    toml.write_text('k = 7\nevery = 2\n[fit]\niters = 11\n[fit.march]\nstep = 0.03\n[select]\npolicy = "low"\n')
    assert main(["pipeline", str(scene), "--config", str(toml), "-k", "5", "--out", str(tmp_path / "r"),
                 "--redo", "render"]) == 0
    cfg = seen["cfg"]
    assert (cfg.k, cfg.every, cfg.fit, cfg.select) == (5, 2, {"iters": 11, "march": {"step": 0.03}}, {"policy": "low"})
    assert cfg.scene == str(scene) and seen["redo"] == ("render",)
    assert main(["pipeline", str(scene), "--config", str(tmp_path / "missing.toml")]) == 2
    assert "missing.toml" in capsys.readouterr().err


def test_demo_generates_its_scene_once_and_uses_demo_settings(tmp_path, monkeypatch, capsys):
    import fastunc.demo_scene as ds

    made, seen, real = [], [], ds.make_demo_scene

    def tiny_scene(out):
        made.append(out)
        return real(out, width=16, height=16, n_train=2, n_test=1, supersample=1)

    monkeypatch.setattr(ds, "make_demo_scene", tiny_scene)
    monkeypatch.setattr(pl, "run_pipeline", lambda cfg, **kw: seen.append((cfg, kw)) or
                        {"results": [], "total_stage_seconds": 1.0})
    out = tmp_path / "demo"
    for _ in range(2):
        assert main(["demo", "--out", str(out), "-k", "5"]) == 0
    assert made == [out / "scene"]  # generated once, then reused
    cfg, kw = seen[-1]
    assert cfg.scene == str(out / "scene") and cfg.out == str(out) and cfg.k == 5
    assert cfg.fit == sg.DEMO_SETTINGS["fit"] and cfg.scr == sg.DEMO_SETTINGS["scr"]
    assert seen[0][1]["ran_before"] == ("scene",) and kw["ran_before"] == ()
    assert "| model |" in capsys.readouterr().out
