"""scripts/views_vs_control.py: the arms' configs and the comparison from hand-made summaries."""

import importlib.util
import sys
from pathlib import Path

import pytest

_SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
sys.path.insert(0, str(_SCRIPTS))
_SPEC = importlib.util.spec_from_file_location("views_vs_control", _SCRIPTS / "views_vs_control.py")
vvc = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(vvc)


def _s(t_cm, acc5, acc10=80.0):
    return {"median_t_cm": t_cm, "median_r_deg": t_cm / 4, "acc_5cm_5deg": acc5, "acc_10cm_10deg": acc10,
            "mean_coord_l1_m": t_cm / 50, "n_queries": 40}


def test_arms_differ_only_in_the_views(tmp_path):
    base_tc = {"scene": "S", "out": "base", "every": 16, "downscale": 4, "steps": 4000, "lr": 1e-3, "l1_warmup": 0.3,
               "seed": 7, "extra": [], "aug_scale": 1.3, "not_a_field_any_more": 1}
    sel = tmp_path / "selection.json"
    c = vvc.arm_config("runs/base", base_tc, "control", 2, 1000, 5e-4, sel, tmp_path / "c", 1)
    v = vvc.arm_config("runs/base", base_tc, "views", 2, 1000, 5e-4, sel, tmp_path / "v", 1)
    r = vvc.arm_config("runs/base", base_tc, "views", 2, 1000, 5e-4, sel, tmp_path / "r", 1, {"view_geometry": "render"})
    rc = vvc.arm_config("runs/base", base_tc, "control", 2, 1000, 5e-4, sel, tmp_path / "rc", 1,
                        {"view_geometry": "render", "max_color_var": 0.005})
    assert v.view_geometry == "tsdf" and r.view_geometry == "render"
    assert (rc.view_geometry, rc.max_color_var) == (c.view_geometry, c.max_color_var)  # the control never changes
    assert v.extra == [str(sel)] and c.extra == []
    for tc in (c, v):  # the pipeline's finetuning of the base, the base's own data settings
        assert (tc.init, tc.steps, tc.lr, tc.seed, tc.l1_warmup, tc.every, tc.downscale, tc.aug_scale) == \
            ("runs/base", 1000, 5e-4, 2, 0.0, 16, 4, 1.3)
    rest = lambda tc: {k: val for k, val in vars(tc).items() if k not in ("extra", "out")}  # noqa: E731
    assert rest(c) == rest(v)


def test_per_seed_differences_and_verdicts():
    base = _s(8.0, 20.0)
    arms = {"control": [_s(7.9, 30.0), _s(7.7, 32.0), _s(7.8, 31.0)],
            "views": [_s(7.0, 36.0), _s(7.1, 40.0), _s(7.4, 31.5)]}
    s = vvc.summarize(base, arms)
    d = s["views_minus_control"]
    assert d["median_t_cm"]["per_seed"] == pytest.approx([-0.9, -0.6, -0.4])
    assert d["acc_5cm_5deg"]["mean"] == pytest.approx((6 + 8 + 0.5) / 3)
    assert s["plateau_check_cm"]["per_seed"] == pytest.approx([-0.1, -0.3, -0.2])
    res = {"info": {"scene": "S", "base": "b", "base_step": 4000, "every": 16, "n_real": 31, "downscale": 4,
                    "steps": 1000, "lr": 5e-4, "n_selected": 100, "render": "r", "k": 100, "n_queries": 40},
           "base": base, "arms": arms, "summary": s}
    md = vvc.results_markdown(res)
    row = next(line for line in md.splitlines() if line.startswith("| **views − control**"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[2].startswith("-0.63 ± 0.21") and "views better" in cells[2]  # beyond 2 std
    assert "within 2 std" in cells[4]  # +4.8 ± 3.2 points at 5 cm: not beyond 2 std
    assert "| control | 3 | 7.80 ± 0.08 |" in md
    assert "-0.10, -0.30, -0.20 cm" in md
    assert "over 0.02 ignored)" in md and "nearest real frames" not in md  # the views arm's defaults, stated
    res["info"].update(max_color_var=0.005, view_color_tol=0.1)
    head = vvc.results_markdown(res).split("\n\n")[1]
    assert "over 0.005 ignored" in head and "nearest real frames by over 0.1" in head


def test_one_seed_is_never_called_a_clear_difference():
    s = vvc.summarize(_s(8.0, 20.0), {"control": [_s(7.0, 30.0)], "views": [_s(6.0, 40.0)]})
    res = {"info": {"scene": "S", "base": "b", "base_step": 1, "every": 4, "n_real": 1, "downscale": 1, "steps": 1,
                    "lr": 1e-3, "n_selected": 1, "render": "r", "k": 1, "n_queries": 1},
           "base": _s(8.0, 20.0), "arms": {"control": [_s(7.0, 30.0)], "views": [_s(6.0, 40.0)]}, "summary": s}
    row = next(line for line in vvc.results_markdown(res).splitlines() if "views − control" in line)
    assert "views better" not in row and row.count("within 2 std") == 5


def test_views_arm_settings_only_on_request(tmp_path):
    base_tc = {"scene": "S", "out": "base", "every": 4, "downscale": 2, "real_fraction": 0.5, "max_color_var": 0.03,
               "extra": []}
    sel = tmp_path / "selection.json"
    plain = vvc.arm_config("b", base_tc, "views", 0, 10, 1e-3, sel, tmp_path / "v", 1,
                           {"real_fraction": None, "max_color_var": None})
    assert (plain.real_fraction, plain.max_color_var) == (0.5, 0.03)  # None keeps the base's
    v = vvc.arm_config("b", base_tc, "views", 0, 10, 1e-3, sel, tmp_path / "v", 1,
                       {"real_fraction": 0.75, "max_color_var": 0.005})
    assert (v.real_fraction, v.max_color_var) == (0.75, 0.005)
    with pytest.raises(ValueError, match="max_colour_var"):
        vvc.arm_config("b", base_tc, "views", 0, 10, 1e-3, sel, tmp_path / "v", 1, {"max_colour_var": 0.01})


@pytest.mark.parametrize("flags,named", [(["--seeds", "2", "--seed-from", "2"], "--seed-from"),
                                         (["--seeds", "2", "--seed-from", "-1"], "--seed-from"),
                                         (["--max-color-var", "0"], "--max-color-var")])
def test_bad_arguments_are_named(tmp_path, flags, named, capsys):
    base, render = tmp_path / "base", tmp_path / "render"
    base.mkdir(), render.mkdir()
    with pytest.raises(SystemExit):
        vvc.main(["--base", str(base), "--render", str(render), "--out", str(tmp_path / "o"), *flags])
    assert named in capsys.readouterr().err


def _frames(t_cm, l1=0.1):
    return [{"name": f"frame-{i:06d}", "t_err_m": t / 100, "r_err_deg": 1.0, "coord_l1_m": l1} for i, t in enumerate(t_cm)]


def test_segments_show_where_an_arm_wins():
    ctrl = [_frames([1, 1, 9, 9, 9, 9]), _frames([1, 9, 9, 9, 9, 9])]
    views = [_frames([9, 9, 1, 1, 1, float("inf")], 0.2), _frames([9, 9, 1, 1, 1, 1], 0.2)]
    segs = vvc.segments({"control": ctrl, "views": views}, 3)
    assert [(g["first"], g["last"], g["n"]) for g in segs] == [("frame-000000", "frame-000001", 2),
                                                               ("frame-000002", "frame-000003", 2),
                                                               ("frame-000004", "frame-000005", 2)]
    assert [g["control"]["acc_5cm_5deg"] for g in segs] == pytest.approx([75.0, 0.0, 0.0])  # mean of 100 and 50
    assert [g["views"]["acc_5cm_5deg"] for g in segs] == pytest.approx([0.0, 100.0, 75.0])  # a failure counts
    assert segs[0]["views"]["mean_coord_l1_m"] == pytest.approx(0.2)
    md = "\n".join(vvc.segments_markdown(segs))
    assert "| frame-000002 – frame-000003 | 2 | 0.0 | 100.0 | +100.0 |" in md
    assert vvc.segments({"control": ctrl, "views": views}, 10)[-1]["n"] == 1  # no more segments than queries
    with pytest.raises(ValueError, match="different queries"):
        vvc.segments({"control": ctrl, "views": [_frames([1, 1])]}, 2)


def test_controls_from_another_comparison_are_waited_for_and_checked(tmp_path, monkeypatch):
    # --controls-from: the control arm of another comparison is used once it is trained and localized, and
    # only if it is the same finetuning of the same base; a different one stops the run, naming it
    run = tmp_path / "other" / "arms" / "control-s1"
    run.mkdir(parents=True)
    base_tc = {"scene": "S"}
    tc = {"scene": "S", "init": "runs/base", "steps": 1500, "lr": 1e-3, "seed": 1, "extra": []}
    monkeypatch.setattr(vvc, "load_checkpoint", lambda r: ({}, {"train_config": dict(tc)}))
    sleeps = []

    def sleep(s):  # the other run finishes while this one waits
        sleeps.append(s)
        (run / "done.json").write_text("{}")
        (run / "localize-confident").mkdir(exist_ok=True)
        (run / "localize-confident" / "report.json").write_text("{}")

    monkeypatch.setattr(vvc.time, "sleep", sleep)
    vvc.wait_for_control(run, base_tc, "runs/base", 1500, 1e-3, 1)
    assert len(sleeps) == 1  # waited once, then went on
    vvc.wait_for_control(run, base_tc, "runs/base", 1500, 1e-3, 1)
    assert len(sleeps) == 1  # complete: no wait
    for bad in ({"steps": 1000}, {"seed": 2}, {"init": "runs/other-base"}, {"extra": ["sel.json"]}):
        tc.update({"steps": 1500, "seed": 1, "init": "runs/base", "extra": [], **bad})
        with pytest.raises(SystemExit, match="control-s1"):
            vvc.wait_for_control(run, base_tc, "runs/base", 1500, 1e-3, 1)


def test_controls_from_must_be_another_folder(tmp_path, capsys):
    base, render = tmp_path / "base", tmp_path / "render"
    base.mkdir(), render.mkdir()
    with pytest.raises(SystemExit):
        vvc.main(["--base", str(base), "--render", str(render), "--out", str(tmp_path / "o"),
                  "--controls-from", str(tmp_path / "o")])
    assert "--controls-from" in capsys.readouterr().err
