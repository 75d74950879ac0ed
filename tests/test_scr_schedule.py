"""E-SCRNet's plateau rule (fastunc.scr_schedule) and its use by the trainer: where cycles end, what the LR
does after a plateau, when restarts stop, resume, and that no test frame takes part in any decision."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

import fastunc.scr_train as st
from fastunc.demo_scene import make_demo_scene
from fastunc.scene import split_names
from fastunc.scr_data import heldout_names
from fastunc.scr_predict import load_checkpoint
from fastunc.scr_schedule import OBSERVATIONS, PLATEAU_START, Schedule, lr_factor, wsd_factor
from fastunc.scr_train import TrainConfig, run_train


def _drive(sched: Schedule, values, until: int) -> list[tuple[int, float]]:
    """Step ``sched`` like the trainer does (one step at a time, observations when due, cycle ends when the
    progress reaches 1) with the validation value ``values(step)``; returns (step, progress) per step."""
    trace, step = [], 0
    while sched.cycle is not None and step < until:
        if sched.progress(step) >= 1.0:
            if not sched.end_cycle(step, values(step)):
                break
            continue
        trace.append((step, sched.progress(step)))
        step += 1
        if sched.due(step):
            sched.observe(step, values(step))
    return trace


def test_a_flat_signal_calls_the_plateau_after_patience_and_compresses_the_rest():
    """Improving by 5 % an observation until step 500, flat after: the plateau is called at the patience-th
    flat observation past the start, the rest of the LR schedule runs in anneal × steps, continuously."""
    steps, patience, anneal = 1000, 4, 0.15
    s = Schedule([steps], patience=patience, tol=0.01, anneal=anneal, first_start=PLATEAU_START)
    every = steps // OBSERVATIONS
    values = lambda k: 0.95 ** min(k, 500) / 1.0  # noqa: E731  (per step: 5 % over 50 steps is > 1 %)
    trace = _drive(s, values, 10_000)
    c = s.done[0]
    assert s.stopped == "plateau" and c.reason == "plateau"
    assert c.plateau == 500 + patience * every  # best at 500; 550, 600, 650, 700 are flat
    assert c.anneal_steps == round(anneal * steps) and c.end == c.plateau + c.anneal_steps
    prog = dict(trace)
    assert prog[c.plateau] == pytest.approx(c.plateau / steps)  # continuous where the plateau is called
    assert prog[c.plateau + c.anneal_steps // 2] == pytest.approx((1 + c.plateau / steps) / 2)
    lrs = [wsd_factor(p, c.plateau_progress) for _, p in trace]
    assert lrs[100:c.plateau + 1] == [1.0] * (c.plateau - 99)  # the peak held until the plateau
    assert all(b < a for a, b in zip(lrs[c.plateau:], lrs[c.plateau + 1:]))  # then a decay, never a jump up
    assert lrs[-1] < 0.02  # to about the floor
    # without a plateau the decay takes the cycle's last anneal share; the cap rule keeps the cosine
    assert wsd_factor(0.5, 1 - anneal) == 1.0 and wsd_factor(1.0, 1 - anneal) == pytest.approx(0.01)
    cap = Schedule([steps], rule="cap")
    assert cap.factor(0.5) == lr_factor(0.5) < 0.6


def test_no_plateau_before_the_start_nor_while_improving():
    """A flat signal from step 0 calls the plateau only ``patience`` observations after the start; a signal
    improving by more than tol at every observation never does (the cycle runs its steps)."""
    steps = 400
    for first in (PLATEAU_START, 0.5):
        s = Schedule([steps], patience=3, first_start=first)
        _drive(s, lambda k: 1.0, 10_000)
        every = steps // OBSERVATIONS
        start = math.ceil(first * steps / every) * every  # the first observation past the start sets the best
        assert s.done[0].plateau == start + 3 * every
    s = Schedule([steps], patience=3, tol=0.01)
    _drive(s, lambda k: 0.97 ** k, 10_000)
    assert s.done[0].reason == "steps" and s.done[0].end == steps
    # the cap rule observes (a report) but never decides; no validation frames: the same
    for kw in ({"rule": "cap"}, {"validated": False}):
        s = Schedule([steps, 200, 200], patience=1, **kw)
        _drive(s, lambda k: 1.0, 10_000)
        assert [c.end for c in s.done] == [400, 600, 800] and s.stopped == "cap"
    with pytest.raises(ValueError, match="stop"):
        Schedule([10], rule="early")


def test_restarts_stop_when_one_gains_under_tol():
    """The first restart always runs; a later one only if the restart before it improved the end-of-cycle
    value by tol; the cap ends it otherwise."""
    ends = {}

    def values(k):  # each cycle's end value is set by the test; inside a cycle, steady improvement
        return ends.get(k, 1.0 / (1 + k))

    s = Schedule([100, 50, 50, 50], tol=0.01)
    ends.update({100: 1.0, 150: 0.9, 200: 0.895})  # restart 1 gains 10 %, restart 2 gains 0.6 %: the last
    _drive(s, values, 10_000)
    assert [c.end for c in s.done] == [100, 150, 200] and s.stopped == "restart gained under tol"
    s = Schedule([100, 50], tol=0.01)
    ends.clear()
    ends.update({100: 1.0, 150: 1.0})  # the first restart runs even when it will not gain
    _drive(s, values, 10_000)
    assert [c.end for c in s.done] == [100, 150] and s.stopped == "cap"
    summary = s.summary()
    assert summary["steps"] == 150 and summary["cap_steps"] == 150
    assert [c["reason"] for c in summary["cycles"]] == ["steps", "steps"]
    json.dumps(summary)


def test_state_round_trip_and_resume_after_a_stop():
    """A schedule rebuilt from its state mid-cycle takes the same decisions; a budget stop or a grown cap
    reopens the last cycle; a plateau-ended training stays ended."""
    values = lambda k: 0.9 ** min(k, 120)  # noqa: E731
    full = Schedule([400, 200])
    _drive(full, values, 10_000)
    part = Schedule([400, 200])
    _drive(part, values, 250)
    again = Schedule([400, 200])
    again.load_state_dict(json.loads(json.dumps(part.state_dict())))
    step = 250
    while again.cycle is not None:
        if again.progress(step) >= 1.0:
            if not again.end_cycle(step, values(step)):
                break
            continue
        step += 1
        if again.due(step):
            again.observe(step, values(step))
    assert again.summary() == full.summary()
    b = Schedule([400])
    _drive(b, values, 50)
    b.stop_budget(50, 0.5)
    b.resume(50)
    assert b.cycle is not None and b.cycle.start == 0 and b.stopped == ""
    grown = Schedule([100], rule="cap")
    _drive(grown, values, 10_000)
    grown.lengths = [150]
    grown.resume(100)
    assert grown.cycle.steps == 150 and grown.progress(100) == pytest.approx(100 / 150)
    ended = Schedule([400])
    _drive(ended, values, 10_000)
    ended.resume(ended.done[-1].end)
    assert ended.cycle is None


# ----------------------------------------------------------------------------------------------
# the trainer

TINY = dict(downscale=1, width=16, head_width=32, batch_size=4, lr=5e-3, ckpt_every=1000, log_every=10,
            restart=0.5, restarts=1, eval_split="", aug_rotation_deg=0, aug_scale=1.0, aug_shift=0)


@pytest.fixture(scope="module")
def no_test_split(tmp_path_factory):
    """A demo scene without a test split (n_test = 0): the stopping rule must not need one."""
    root = make_demo_scene(tmp_path_factory.mktemp("notest") / "scene", width=64, height=48, n_train=24, n_test=0,
                           supersample=1)
    (root / "split_test.txt").unlink()
    with pytest.raises(ValueError, match="no split 'test'"):
        split_names(root, "test")
    return root


def test_validation_frames_are_left_out_training_frames_never_test_frames(tmp_path):
    scene = make_demo_scene(tmp_path / "scene", width=32, height=24, n_train=24, n_test=6, supersample=1)
    train, test = split_names(scene, "train"), split_names(scene, "test")
    held = heldout_names(scene, "train", 4, 5)
    assert len(held) == 5 and set(held) <= set(train) and not set(held) & set(train[::4]) and not set(held) & set(test)
    assert heldout_names(scene, "train", 1, 5) == [] and heldout_names(scene, "train", 4, 0) == []
    assert heldout_names(scene, "train", 4, 100) == [n for n in train if n not in train[::4]]


def test_trainer_stops_on_the_plateau_without_a_test_split_and_resumes_identically(no_test_split, tmp_path,
                                                                                     monkeypatch):
    """--stop plateau on a scene with no test split: validation on left-out training frames (logged), the
    first cycle ends early on its plateau (a tol no tiny net meets), the restart runs, the checkpoint says
    why; killed mid-run and resumed, it ends bit-identical and takes the same decisions; --stop cap runs the
    whole cap."""
    cfg = TrainConfig(scene=str(no_test_split), out=str(tmp_path / "full"), steps=100, seed=4, every=4,
                      stop="plateau", val_frames=4, val_tol=0.5, val_patience=2, **TINY)
    seen = []
    real = st.validation_error
    monkeypatch.setattr(st, "validation_error", lambda net, views: seen.append([v.name for v in views]) or real(net, views))
    run_train(cfg)
    _, ck = load_checkpoint(tmp_path / "full")
    stop = ck["stop"]
    first, second = stop["cycles"]
    assert first["reason"] == "plateau" and first["end"] < 100 and first["plateau"] < first["end"]
    assert second["start"] == first["end"] and stop["stopped"] in ("plateau", "cap", "restart gained under tol")
    assert ck["step"] == second["end"] < 150 and ck["final"]
    names = set(split_names(no_test_split, "train"))
    assert ck["val_frames"] == heldout_names(no_test_split, "train", 4, 4) and set(ck["val_frames"]) <= names
    assert all(s == ck["val_frames"] for s in seen) and not set(ck["val_frames"]) & set(sorted(names)[::4])
    val = st.read_curve(tmp_path / "full", "validation.jsonl")
    assert val and all(np.isfinite(p["val_median_m"]) for p in val)
    assert first["val_end"] == pytest.approx([p for p in val if p["step"] == first["end"]][0]["val_median_m"])
    # killed after a checkpoint inside the first cycle, resumed: the same weights and the same schedule
    cut = replace(cfg, out=str(tmp_path / "cut"), ckpt_every=25)
    real_save = st.save_checkpoint

    def save_then_die(path, payload):
        real_save(path, payload)
        if payload["step"] == 75:  # after the plateau (called at 60 at the earliest)
            raise KeyboardInterrupt

    monkeypatch.setattr(st, "save_checkpoint", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        run_train(cut)
    monkeypatch.setattr(st, "save_checkpoint", real_save)
    run_train(replace(cut, resume=True))
    _, ck2 = load_checkpoint(tmp_path / "cut")
    assert ck2["stop"] == stop and ck2["step"] == ck["step"]
    a, b = load_checkpoint(tmp_path / "full")[0].state_dict(), load_checkpoint(tmp_path / "cut")[0].state_dict()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    # the cap: every step, the validation still logged as a report
    run_train(replace(cfg, out=str(tmp_path / "cap"), stop="cap"))
    _, ck3 = load_checkpoint(tmp_path / "cap")
    assert ck3["step"] == 150 and [c["reason"] for c in ck3["stop"]["cycles"]] == ["steps", "steps"]
    assert st.read_curve(tmp_path / "cap", "validation.jsonl")
    with pytest.raises(ValueError, match="stop"):
        TrainConfig(scene="", stop="never")
