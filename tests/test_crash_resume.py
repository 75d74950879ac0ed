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
@pytest.mark.parametrize("stage", ["fit", "scr"])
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
    w = ck["model"]["table"] if stage == "fit" else next(iter(ck["state_dict"].values()))
    first = (0,) * w.dim()
    w[first] = torch.nextafter(w[first], torch.tensor(float("inf"), dtype=w.dtype))
    (tmp_path / "ulp").mkdir()
    torch.save(ck, tmp_path / "ulp" / "checkpoint.pt")
    diff = cr.compare(tmp_path / stage / "straight", tmp_path / "ulp", stage)
    assert not diff["identical"] and 0 < diff["max_abs_diff"] < 1e-6
