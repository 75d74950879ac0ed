"""scripts/crash_resume.py: a fit (deterministic mode) and an E-SCRNet training (one thread), each SIGKILLed
after its first checkpoint and resumed, end bit-identical to their uninterrupted runs."""

import importlib.util
import random
from pathlib import Path

import pytest

from fastunc.demo_scene import make_demo_scene

_SPEC = importlib.util.spec_from_file_location("crash_resume",
                                               Path(__file__).resolve().parents[1] / "scripts" / "crash_resume.py")
cr = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(cr)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_demo_scene(tmp_path_factory.mktemp("scene") / "demo", width=40, height=30, n_train=16, n_test=3,
                           supersample=1)


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["fit", "scr", "finetune"])
def test_killed_after_the_first_checkpoint_and_resumed_is_bit_identical(scene, tmp_path, stage):
    # kill at once when the first checkpoint appears (delay 0: the run is then surely still going) and at a
    # random point within the next second
    rows = cr.run_stage(stage, scene, tmp_path, [0.0, random.Random(1).uniform(0.0, 1.0)])
    assert rows[0]["killed"] and rows[0]["checkpoint_step_at_kill"] < rows[0]["final_step"]
    for r in rows:
        assert r["identical"], r
        assert r["temp_files_left"] == [] and r["tensors"] > 10
    # the comparison can fail: the same checkpoint with one weight moved by one ulp is not the same
    import torch

    ck = torch.load(tmp_path / stage / "straight" / "checkpoint.pt", weights_only=False)
    if stage == "finetune":  # the plateau rule decided mid-run (and the resumed runs' schedules matched: compare)
        assert ck["stop"]["cycles"][0]["reason"] == "plateau" and ck["step"] < cr.FT_TINY["steps"]
    w = ck["model"]["table"] if stage == "fit" else next(iter(ck["state_dict"].values()))
    first = (0,) * w.dim()
    w[first] = torch.nextafter(w[first], torch.tensor(float("inf"), dtype=w.dtype))
    (tmp_path / "ulp").mkdir()
    torch.save(ck, tmp_path / "ulp" / "checkpoint.pt")
    diff = cr.compare(tmp_path / stage / "straight", tmp_path / "ulp", stage)
    assert not diff["identical"] and 0 < diff["max_abs_diff"] < 1e-6


@pytest.mark.slow
def test_render_killed_after_its_first_view_and_rerun_writes_the_same_views(scene, tmp_path):
    # killed the moment its first view's colour PNG appears (of 24): the re-run renders the rest
    [row] = cr.run_render(scene, tmp_path, [0.0])
    assert row["killed"] and 0 < row["views_at_kill"] < row["views"] == cr.RENDER_TINY["candidates"]
    assert row["identical"], row
    assert row["temp_files_left"] == [] and row["files_compared"] == 4 * row["views"]
    # the comparison can fail: one uncertainty value moved by one ulp, or a summary statistic changed
    import json
    import shutil

    import numpy as np

    straight = tmp_path / "render" / "straight"
    bad = tmp_path / "bad"
    shutil.copytree(straight, bad)
    npz = bad / "frames" / "frame-000003.unc.npz"
    with np.load(npz) as z:
        arrays = {k: z[k].copy() for k in z.files}
    k = sorted(arrays)[0]
    arrays[k].flat[0] = np.nextafter(arrays[k].flat[0], np.float32(np.inf))
    np.savez(npz, **arrays)
    diff = cr.compare_render(straight, bad)
    assert not diff["identical"] and diff["differences"] == ["frames/frame-000003.unc.npz: arrays differ"]
    shutil.copy(straight / "frames" / "frame-000003.unc.npz", npz)
    s = json.loads((bad / "summary.json").read_text())
    s["views"][5]["depth_var_mean"] += 1e-9
    (bad / "summary.json").write_text(json.dumps(s))
    diff = cr.compare_render(straight, bad)
    assert not diff["identical"] and diff["differences"][0].startswith("summary.json.views[5].depth_var_mean")


@pytest.mark.slow
def test_pipeline_killed_between_stages_and_rerun_skips_exactly_the_finished_ones(scene, tmp_path):
    # killed as soon as the render stage's marker appears: fit, candidates and render are complete (scr may
    # have written its started marker in the 20 ms before the kill: then it resumes)
    [row] = cr.run_pipeline_kills(scene, tmp_path, ["after:render"])
    assert row["killed"] and row["complete_at_kill"] == ["fit", "candidates", "render"]
    scr = "resumed" if row["started_at_kill"] == ["scr"] else "ran"
    assert row["started_at_kill"] in ([], ["scr"])
    assert row["rerun"] == {"fit": "skipped", "candidates": "skipped", "render": "skipped", "scr": scr,
                            "select": "ran", "finetune": "ran", "control": "ran", "localize": "ran"}
    assert row["rerun_finished"] == row["skipped_unfinished"] == row["markers_missing_after"] == []
    assert row["identical"], row
    assert row["temp_files_left"] == [] and row["json_files"] >= 5
    # the comparison can fail: a report field of the resumed run changed
    import json

    resumed = tmp_path / "pipeline" / "kill0"
    r = json.loads((resumed / "report.json").read_text())
    r["fit"]["psnr"] += 1e-9
    (resumed / "report.json").write_text(json.dumps(r))
    diff = cr.compare_pipeline(tmp_path / "pipeline" / "straight", resumed)
    assert not diff["identical"] and diff["differences"][0].startswith("report.json.fit.psnr")


def test_a_rerun_render_clears_the_temporary_files_a_kill_left(scene, tmp_path):
    # a kill in the middle of a view's write leaves .NAME.XXXX.tmp (atomic writes): the re-run removes them and
    # renders what is missing, the complete views kept
    fit_run, poses = cr.render_setup(scene, tmp_path)
    out = tmp_path / "r"
    argv = [str(a) for a in cr._render_argv(fit_run, poses, out)]
    from fastunc.cli import main

    assert main(argv) == 0
    stale = [out / "frames" / ".frame-000002.unc.npz.k1ll3d00.tmp", out / ".summary.json.k1ll3d00.tmp"]
    for p in stale:
        p.write_bytes(b"partial")
    (out / "frames" / "frame-000004.color.png").unlink()  # a view the kill had not finished
    assert main(argv) == 0
    assert not any(p.exists() for p in stale) and (out / "frames" / "frame-000004.color.png").is_file()
