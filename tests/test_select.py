"""``fastunc select``: pruning by each criterion, scoring over reliable pixels only, each policy,
the output files and their use by ``scr train --extra``.

The render folder is hand-made (32x24 views whose uncertainty maps and summary rows are written
here), and the E-SCRNet is a stand-in whose epistemic uncertainty at a cell is the red channel of
the view's pixel there (/255), so every view's score is known exactly.
"""

import csv
import json
from types import SimpleNamespace

import numpy as np
import pytest

from fastunc import select as sel
from fastunc.cli import main
from fastunc.io import atomic_save_npz, atomic_write_json, atomic_write_png, atomic_write_text
from fastunc.render_views import depth_to_png_mm, view_stats
from fastunc.scr_data import extra_source, load_render_views
from fastunc.scr_train import TrainConfig
from fastunc.select import SelectConfig, choose_views, prune_reasons, reliable_cells, run_select, view_score

H, W = 24, 32  # 3 x 4 output cells
DEFAULT = SelectConfig(render_dir="", scr_run="")
K = np.array([[30.0, 0, 16.0], [0, 30.0, 12.0], [0, 0, 1]])


def _view(red: float, *, depth=2.0, color_var=1e-3, depth_var=1e-3, opacity=1.0):
    """Uniform maps; ``red`` is the stand-in net's epistemic score."""
    f = lambda v: np.full((H, W), v, np.float32)  # noqa: E731
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = round(red * 255)
    rgb[..., 1] = 90
    return {"rgb": rgb, "depth": f(depth), "color_var": f(color_var), "depth_var": f(depth_var),
            "opacity": f(opacity), "oob": False}


def _views():
    v = {}
    v["ok_mid"] = _view(0.5)
    v["ok_top"] = _view(0.75)
    v["ok_low"] = _view(0.1)
    # 0.7 on its reliable cells; its first cell column (a quarter) is 1.0 but over the pixel colour-
    # variance threshold (0.05 > 0.02). Counting those pixels would score it 0.77 > ok_top's 0.75.
    m = _view(0.7)
    m["rgb"][:, :8, 0] = 255
    m["color_var"][:, :8] = 0.05  # the view's mean stays 0.013 < 0.04: not pruned as a whole
    v["masked"] = m
    v["close"] = _view(0.95, depth=0.3)
    v["noisy_depth"] = _view(0.95, depth_var=1.5 * DEFAULT.max_depth_var)
    v["noisy_color"] = _view(0.95, color_var=1.5 * DEFAULT.max_color_var)
    v["outside"] = _view(0.95)
    v["outside"]["oob"] = True
    few = _view(0.95, opacity=0.2)
    few["opacity"][:8, :8] = 1.0  # one reliable cell of 12 (8 % < 10 %)
    v["few"] = few
    v["empty"] = _view(0.95, opacity=0.0)
    return v


EXPECTED_REASON = {"close": "too_close", "noisy_depth": "depth_var", "noisy_color": "color_var",
                   "outside": "out_of_bounds", "few": "few_reliable_pixels", "empty": "no_opaque_pixels"}
SCORES = {"ok_mid": 128 / 255, "ok_top": 191 / 255, "ok_low": 26 / 255, "masked": 178 / 255}


@pytest.fixture(scope="module")
def render_dir(tmp_path_factory):
    """A render-stage folder: frames/*.{color,depth}.png, .pose.txt, .unc.npz, summary.json."""
    root = tmp_path_factory.mktemp("sel") / "render"
    rows = []
    for i, (pid, v) in enumerate(_views().items()):
        stem = f"frame-{i:06d}"
        unc = {k: v[k] for k in ("depth", "color_var", "depth_var", "opacity")}
        atomic_write_png(root / "frames" / f"{stem}.depth.png", depth_to_png_mm(unc["depth"], unc["opacity"], 0.5))
        c2w = np.eye(4)
        c2w[0, 3] = 0.1 * i
        atomic_write_text(root / "frames" / f"{stem}.pose.txt", "".join(" ".join(map(str, r)) + "\n" for r in c2w))
        atomic_save_npz(root / "frames" / f"{stem}.unc.npz", **unc)
        atomic_write_png(root / "frames" / f"{stem}.color.png", v["rgb"])
        rows.append({"index": i, "frame": stem, "pose_id": pid, **view_stats(unc, 0.5), "out_of_bounds": v["oob"]})
    atomic_write_text(root / "camera-intrinsics.txt", "".join(" ".join(map(str, r)) + "\n" for r in K))
    atomic_write_json(root / "summary.json", {"views": rows})
    return root


@pytest.fixture
def fake_net(monkeypatch, render_dir):
    """Stand-in E-SCRNet: epistemic [h, w, 3] = red channel at the cell centres / 255."""
    ckpt = {"center": [0.0, 0.0, 0.0], "step": 1,
            "train_config": {"scene": str(render_dir), "downscale": 1, "split": "all"}}
    monkeypatch.setattr(sel, "load_checkpoint", lambda run: (SimpleNamespace(evidential=True), ckpt))

    def predict(net, rgb, center):
        e = rgb[4::8, 4::8, 0].astype(np.float32) / 255.0
        return {"epistemic": np.repeat(e[..., None], 3, -1), "coords": np.zeros(e.shape + (3,), np.float32)}

    monkeypatch.setattr(sel, "predict_frame", predict)


def _names(render_dir):
    rows = json.loads((render_dir / "summary.json").read_text())["views"]
    return {r["pose_id"]: r["frame"] for r in rows}


def test_prune_reasons_each_criterion():
    cfg = DEFAULT
    ok = {"depth_median": 2.0, "depth_var_mean": 0.01, "color_var_mean": 0.005, "out_of_bounds": False}
    assert prune_reasons(ok, cfg) == []
    assert prune_reasons({**ok, "depth_median": 0.49}, cfg) == ["too_close"]
    assert prune_reasons({**ok, "depth_var_mean": 0.101}, cfg) == ["depth_var"]
    assert prune_reasons({**ok, "color_var_mean": 0.041}, cfg) == ["color_var"]
    assert prune_reasons({**ok, "depth_var_mean": 0.1, "color_var_mean": 0.04}, cfg) == []  # at the threshold: kept
    assert prune_reasons({**ok, "out_of_bounds": True}, cfg) == ["out_of_bounds"]
    assert prune_reasons({**ok, "depth_median": float("nan")}, cfg) == ["no_opaque_pixels"]
    # every failing test is listed, in PRUNE_REASONS order
    assert prune_reasons({**ok, "color_var_mean": 1.0, "depth_median": 0.1}, cfg) == ["too_close", "color_var"]
    # thresholds are settings
    assert prune_reasons({**ok, "depth_median": 0.49}, SelectConfig("", "", z_min=0.4)) == []
    assert prune_reasons({**ok, "out_of_bounds": True}, SelectConfig("", "", prune_out_of_bounds=False)) == []


def test_scoring_and_policies_on_given_maps():
    epi = np.array([[0.1, 0.2], [0.3, 10.0]])
    rel = np.array([[True, True], [True, False]])
    score, frac = view_score(np.repeat(epi[..., None], 3, -1), rel)
    assert score == pytest.approx(0.2) and frac == 0.75
    assert np.isnan(view_score(epi, np.zeros((2, 2), bool))[0])
    w = np.zeros((16, 24), np.float32)
    w[4, 12] = 0.5  # the centre pixel of cell (0, 1)
    w[5, 5] = 1.0  # not a cell centre
    assert reliable_cells(w, (2, 3)).tolist() == [[False, True, False], [False, False, False]]
    scores = {"a": 0.3, "b": 0.9, "c": 0.1, "d": 0.9}
    assert choose_views(scores, 2, "high") == ["b", "d"]  # tie: view order
    assert choose_views(scores, 2, "low") == ["c", "a"]
    assert choose_views(scores, 10, "high") == ["b", "d", "a", "c"]
    r0 = choose_views(scores, 2, "random", seed=0)
    assert r0 == [list(scores)[i] for i in np.random.default_rng(0).permutation(4)[:2]]
    assert r0 == choose_views(scores, 2, "random", seed=0)
    assert {tuple(choose_views(scores, 2, "random", seed=s)) for s in range(6)} != {tuple(r0)}
    with pytest.raises(ValueError, match="policy"):
        choose_views(scores, 1, "best")


@pytest.mark.parametrize("policy,k,expected", [
    ("high", 1, ["ok_top"]),  # masked would win if its unreliable column counted
    ("high", 2, ["ok_top", "masked"]),
    ("low", 2, ["ok_low", "ok_mid"]),
    ("high", 9, ["ok_top", "masked", "ok_mid", "ok_low"]),  # fewer than k survive: all kept
])
def test_run_select_picks_expected_views(render_dir, fake_net, tmp_path, policy, k, expected):
    names = _names(render_dir)
    out = tmp_path / f"sel-{policy}.json"
    res = run_select(SelectConfig(str(render_dir), "scr", k=k, policy=policy, out=str(out)))
    assert res["selected_frames"] == [names[p] for p in expected]
    by_id = {v["pose_id"]: v for v in res["views"]}
    for pid, reason in EXPECTED_REASON.items():
        assert by_id[pid]["status"] == "pruned" and by_id[pid]["reason"] == reason, pid
    for pid, s in SCORES.items():
        assert by_id[pid]["score"] == pytest.approx(s, abs=1e-6), pid
    assert by_id["masked"]["reliable_fraction"] == pytest.approx(0.75)
    assert [by_id[p]["rank"] for p in ("ok_top", "masked", "ok_mid", "ok_low")] == [1, 2, 3, 4]
    assert res["counts"]["scored"] == 4 and res["counts"]["pruned"]["too_close"] == 1
    # files: JSON, CSV and figure beside each other; the JSON is an --extra source for scr train
    on_disk = json.loads(out.read_text())
    assert on_disk["selected_frames"] == res["selected_frames"]
    rows = list(csv.DictReader(out.with_suffix(".csv").open()))
    assert [r["pose_id"] for r in rows if r["status"] == "selected"] == sorted(expected, key=lambda p: names[p])
    assert {r["pose_id"]: r["reason"] for r in rows if r["status"] == "pruned"} == EXPECTED_REASON
    assert out.with_suffix(".png").is_file()
    root, chosen = extra_source(out)
    assert root.resolve() == render_dir.resolve() and chosen == res["selected_frames"]
    views = load_render_views(root, np.zeros(3), TrainConfig(scene=""), names=chosen)
    assert [v.name for v in views] == chosen
    # copied one folder deeper, its relative render_dir misses; the absolute one still finds the views
    moved = tmp_path / "a" / "b" / "copy.json"
    moved.parent.mkdir(parents=True)
    moved.write_text(out.read_text())
    assert not (moved.parent / on_disk["render_dir"]).is_dir()
    root2, chosen2 = extra_source(moved)
    assert root2.resolve() == render_dir.resolve() and chosen2 == chosen
    lost = dict(on_disk, render_dir_abs=str(tmp_path / "gone"))
    moved.write_text(json.dumps(lost))
    with pytest.raises(FileNotFoundError, match="copy.json: its render folder"):
        extra_source(moved)


def test_random_policy_is_seeded(render_dir, fake_net, tmp_path):
    names = _names(render_dir)
    scored = [names[p] for p in ("ok_mid", "ok_top", "ok_low", "masked")]  # view order
    picks = []
    for seed in (0, 0, 3):
        res = run_select(SelectConfig(str(render_dir), "scr", k=2, policy="random", seed=seed,
                                      out=str(tmp_path / f"r{seed}.json"), previews=False))
        picks.append(res["selected_frames"])
        assert res["selected_frames"] == [scored[i] for i in np.random.default_rng(seed).permutation(4)[:2]]
    assert picks[0] == picks[1]


def test_pixel_thresholds_change_what_is_reliable(render_dir, fake_net, tmp_path):
    # with a looser colour threshold the masked view's bright column counts, and it wins
    res = run_select(SelectConfig(str(render_dir), "scr", k=1, pixel_max_color_var=0.1, out=str(tmp_path / "s.json"),
                                  previews=False))
    assert res["selected_frames"] == [_names(render_dir)["masked"]]


def test_cli(render_dir, fake_net, tmp_path, capsys):
    out = tmp_path / "cli.json"
    assert main(["select", str(render_dir), "--scr", "scr", "-k", "2", "--policy", "low", "--z-min", "0.2",
                 "--out", str(out), "--no-previews"]) == 0
    msg = capsys.readouterr().out
    assert "2 of 10 views kept" in msg and str(out) in msg
    res = json.loads(out.read_text())
    # z_min 0.2: the close view survives pruning, and is scored (0.95: not among the lowest two)
    by_id = {v["pose_id"]: v for v in res["views"]}
    assert by_id["close"]["status"] == "scored" and res["config"]["z_min"] == 0.2
    assert main(["select", str(tmp_path / "nope"), "--scr", "scr"]) == 2
    assert "nope" in capsys.readouterr().err


def test_a_rerun_clears_the_temporary_files_a_killed_selection_left_and_only_those(render_dir, fake_net, tmp_path):
    # a SIGKILL mid-write leaves .NAME.XXXX.tmp beside the selection's outputs; the next run removes its own
    # (JSON, CSV, figure) and leaves any other file's alone (the folder may be the render folder)
    out = tmp_path / "s.json"
    mine = [tmp_path / f".s.{ext}.k1ll3d00.tmp" for ext in ("json", "csv", "png")]
    other = tmp_path / ".summary.json.k1ll3d00.tmp"
    for p in mine + [other]:
        p.write_bytes(b"partial")
    res = run_select(SelectConfig(str(render_dir), "scr", k=2, out=str(out)))
    assert not any(p.exists() for p in mine) and other.is_file()
    assert json.loads(out.read_text())["selected_frames"] == res["selected_frames"]
