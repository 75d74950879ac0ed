"""scripts/reproduce_tables.py: the tables from hand-made results, and a tiny end-to-end run that
resumes without retraining anything."""

import importlib.util
import json
import math
from pathlib import Path

import pytest

from test_pipeline import TINY

_SPEC = importlib.util.spec_from_file_location("reproduce_tables",
                                               Path(__file__).resolve().parents[1] / "scripts" / "reproduce_tables.py")
rt = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(rt)


def _summary(t_cm, acc=50.0):
    return {"acc_5cm_5deg": acc, "median_t_cm": t_cm, "median_r_deg": t_cm / 10, "mean_t_cm": 2 * t_cm,
            "mean_r_deg": t_cm / 5, "mean_coord_l1_m": t_cm / 100, "ransac_ms_mean": 10.0,
            "mean_correspondences": 100.0}


def test_aggregate_mean_std_over_finite_seeds():
    agg = rt.aggregate([_summary(4.0), _summary(6.0), {**_summary(5.0), "median_t_cm": math.inf}])
    assert agg["mean_t_cm"] == pytest.approx((10.0, 1.632993, 3), rel=1e-5)
    assert agg["median_t_cm"] == pytest.approx((5.0, 1.0, 2))  # the inf seed is left out
    assert agg["acc_2cm_2deg"][2] == 0  # a key no seed has


def test_tables_markdown_rows_and_missing_rows():
    res = {"scene": "s", "info": {"k": 7, "every": 4, "n_real": 10, "n_all": 40},
           "rows": {"high": [_summary(4.0), _summary(6.0)], "scrnet": [_summary(9.0, acc=12.5)]}}
    md = rt.tables_markdown(res)
    for title in ("Table IV", "Table III", "Table V", "Table VI"):
        assert title in md
    assert "| high score (ours) | 2 | 5.00 ± 1.00, 0.50 ± 0.10 |" in md
    assert "| SCRNet (L1) | 1 | 12.5 | 9.00, 0.90 |" in md
    assert "| low score | 0 | (not run) |" in md
    assert "SCRNet, all 40 training frames" in md and "k = 7" in md


def test_tables_markdown_gives_the_method_comparison_per_seed():
    """Ours − control paired by seed (a seed with one arm missing is left out) and the plateau check."""
    res = {"scene": "s", "info": {"k": 7},
           "rows": {"escrnet": [_summary(6.0)], "high": [_summary(4.0, acc=70.0), _summary(4.5, acc=60.0), {}],
                    "control": [_summary(5.0, acc=62.0), _summary(5.0, acc=56.0), _summary(5.5)]}}
    md = rt.tables_markdown(res)
    assert "## The method's own comparison" in md
    assert "| ours − control, mean ± std | 2 | -0.75 ± 0.25 | +6.0 ± 2.0 |" in md
    assert "| per seed | | -1.00, -0.50 | +8.0, +4.0 |" in md
    assert "moved the base's median by -1.00, -1.00, -0.50 cm" in md
    d = rt.paired_differences([_summary(1.0)], [], ["median_t_cm"])  # nothing pairs
    assert d["median_t_cm"]["per_seed"] == [] and math.isnan(d["median_t_cm"]["mean"])
    assert "own comparison" not in rt.tables_markdown({"scene": "s", "info": {}, "rows": {"high": [_summary(4.0)]}})


@pytest.fixture
def scene(pipe_scene):
    return pipe_scene  # conftest.py's


def test_units_put_every_row_once_before_the_further_seeds(scene, tmp_path):
    """An interrupted run fills each table first: the comparison's seeds, then seed 0 of every other row, the
    SCRNets, and only then the other rows' further seeds (each finetuning after its selection)."""
    cfg = rt.PipelineConfig(scene=str(scene), out=str(tmp_path / "pipeline")).merged(rt.SCENE_SETTINGS).validate()
    names = [u.name for u in rt.Reproduction(cfg, tmp_path, 3).units()]
    trains = [n.split(" ", 1)[1] for n in names if n.startswith(("finetune ", "train "))]
    assert trains == ["high-s1", "control-s1", "high-s2", "control-s2", "low-s0", "random-s0", "noprune-s0",
                      "scrnet", "scrnet_all", "low-s1", "random-s1", "noprune-s1", "low-s2", "random-s2",
                      "noprune-s2"]
    for n in names:
        if n.startswith("finetune ") and not n.startswith("finetune control"):
            row, seed = n.split(" ")[1].split("-s")
            sel = f"select select-{row}" + (f"-s{seed}" if row == "random" else "")
            assert names.index(sel) < names.index(n)


def test_tiny_run_end_to_end_then_resumes(scene, tmp_path, monkeypatch):
    cfg = tmp_path / "tiny.json"
    # the tiny fit's views are noisy: pixel thresholds off too, so the selected views are trained on
    cfg.write_text(json.dumps({**TINY, "finetune": {"max_color_var": 10.0, "max_depth_var": 10.0, "min_opacity": 0.0}}))
    out = tmp_path / "tables"
    # the serial engine (Ray, when installed, is the default: tests/test_sweep.py runs that one)
    args = ["--scene", str(scene), "--out", str(out), "--seeds", "2", "--config", str(cfg), "--engine", "serial"]
    assert rt.main(args) == 0
    res = json.loads((out / "tables.json").read_text())
    n = {name: len(v) for name, v in res["rows"].items()}
    assert n == {"escrnet": 1, "escrnet_all": 1, "escrnet_uncertain": 1, "high": 2, "control": 2, "low": 2,
                 "random": 2, "noprune": 2, "scrnet": 1, "scrnet_all": 1}
    assert res["info"]["n_real"] == 4 and res["info"]["n_all"] == 12
    # the selected views reached finetuning: k = 3 extra views over the 4 real frames
    from fastunc.scr_predict import load_checkpoint
    assert int(load_checkpoint(out / "rows" / "low-s0")[1]["n_views"]) == 4 + 3
    assert int(load_checkpoint(out / "rows" / "control-s1")[1]["n_views"]) == 4
    md = (out / "tables.md").read_text()
    assert "(not run)" not in md

    def no_training(*a, **k):
        raise AssertionError("a finished row was trained again")

    monkeypatch.setattr(rt, "run_train", no_training)
    monkeypatch.setattr(rt, "run_select", no_training)
    monkeypatch.setattr(rt, "run_localize", no_training)
    assert rt.main(args) == 0
    assert json.loads((out / "tables.json").read_text())["rows"] == res["rows"]
