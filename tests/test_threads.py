"""fastunc.threads: a stage's ``threads = 0`` follows FASTUNC_THREADS / the cores; bad values are named."""

import pytest
import torch

from fastunc.localizer import LocalizeConfig
from fastunc.scr_train import TrainConfig
from fastunc.select import SelectConfig
from fastunc.threads import available_cores, bind_grant, follow_grant, num_threads, resolve_threads, torch_threads


def test_zero_follows_the_environment(monkeypatch):
    monkeypatch.setenv("FASTUNC_THREADS", "1")
    assert num_threads() == 1 and resolve_threads(0) == 1
    monkeypatch.delenv("FASTUNC_THREADS")
    assert resolve_threads(0) == available_cores() >= 1
    assert resolve_threads(3) == 3  # an explicit count wins over the environment


def test_stage_defaults_are_zero():
    # the torch stages take the run's thread count unless a config says otherwise
    assert TrainConfig(scene="x").threads == 0
    assert SelectConfig.__dataclass_fields__["threads"].default == 0
    assert LocalizeConfig.__dataclass_fields__["threads"].default == 0


def test_torch_threads_sets_torch(monkeypatch):
    before = torch.get_num_threads()
    try:
        monkeypatch.setenv("FASTUNC_THREADS", "1")
        assert torch_threads(0) == 1 and torch.get_num_threads() == 1
        n = 2 if before != 2 else 1
        assert torch_threads(n) == n and torch.get_num_threads() == n
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("bad", [-1, 1.5])
def test_bad_counts_are_named(bad):
    with pytest.raises(ValueError, match="threads"):
        resolve_threads(bad)


def test_bad_environment_is_named(monkeypatch):
    monkeypatch.setenv("FASTUNC_THREADS", "two")
    with pytest.raises(ValueError, match="FASTUNC_THREADS"):
        num_threads()
    monkeypatch.setenv("FASTUNC_THREADS", "0")
    with pytest.raises(ValueError, match="FASTUNC_THREADS"):
        num_threads()
    with pytest.raises(ValueError, match="threads"):
        TrainConfig(scene="x", threads=-2)


def test_follow_grant_sets_torch_to_the_bound_grant_and_nothing_without_one():
    import multiprocessing as mp

    before = torch.get_num_threads()
    grants = mp.get_context("spawn").RawArray("i", 2)
    try:
        torch.set_num_threads(1)
        assert follow_grant() == 1  # not bound: left alone
        bind_grant(grants, 1)
        grants[1] = 2
        assert follow_grant() == 2 and torch.get_num_threads() == 2
        grants[1] = 0  # a slot not (or no longer) granted: left alone
        assert follow_grant() == 2
        bind_grant(grants, None)
        grants[1] = 1
        assert follow_grant() == 2
    finally:
        bind_grant(None, None)
        torch.set_num_threads(before)
