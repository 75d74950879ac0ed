"""Deterministic mode: a run that, for a fixed config, seed and thread count, repeats bit for bit.

Why a fit was not repeatable.  On more than one CPU thread torch accumulates the backward of an
index (``x[idx]``: ``index_put_(accumulate=True)``) of float32 with parallel atomic adds once it has
at least 32768 elements, so the order of the additions, and with it the rounding, changes from run
to run.  The fit hits it in ``origins[ri]`` / ``dirs[ri]`` / ``ray_sh[ri]`` (camera refinement: the
sample positions' gradient flows back to the rays) and in the per-frame appearance ``A[img]``
(``4096 x 9`` elements per batch).  A difference of one rounding (1e-11 in a pose gradient, seen from
the 13th step of a tiny fit) is carried by Adam's normalised steps into rarely hit hash-table rows,
which ended 4.8e-3 apart (relative) after 120 steps.  The Taichi kernels were not the cause: on the
CPU the table's gradient is a race-free walk per level and every other kernel is per ray or per point.

:func:`deterministic` turns torch's deterministic algorithms on for a block (the index backward then
adds serially) and :mod:`fastunc.kernels.encoding` reads the same switch to use its race-free table
backward on CUDA too (no atomics).  Results then depend on the thread count only through the
reduction splits, so the same count must be used to repeat a run (and to resume it bit-identically).

Environment:
    FASTUNC_DETERMINISTIC   ``1``/``on``/``true`` forces deterministic mode on in every stage that
                            honours it (tests and resume checks set it), ``0``/``off``/``false`` off;
                            unset: the stage config decides.
"""

from __future__ import annotations

import contextlib
import os

import torch

__all__ = ["deterministic", "resolve_deterministic", "forced_on", "ENV"]

ENV = "FASTUNC_DETERMINISTIC"
_ON, _OFF = ("1", "on", "true", "yes"), ("0", "off", "false", "no")


def resolve_deterministic(configured: bool) -> bool:
    """Whether a stage runs deterministically: ``$FASTUNC_DETERMINISTIC`` when set, else ``configured``."""
    env = os.environ.get(ENV, "").strip().lower()
    if not env:
        return bool(configured)
    if env in _ON:
        return True
    if env in _OFF:
        return False
    raise ValueError(f"{ENV} must be one of {_ON + _OFF}, got {os.environ[ENV]!r}")


@contextlib.contextmanager
def deterministic(enabled: bool = True):
    """Run the block with torch's deterministic algorithms ``enabled`` (restored afterwards).

    ``enabled=False`` leaves the process's setting alone (it does not switch it off)."""
    if not enabled:
        yield
        return
    prev, prev_warn = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(prev, warn_only=prev_warn)


@contextlib.contextmanager
def forced_on(on: bool = True):
    """With ``on``: ``$FASTUNC_DETERMINISTIC=1`` for the block (restored afterwards), so that every stage run
    in it, and every child process it starts, is deterministic whatever its config says; without, nothing
    changes."""
    if not on:
        yield
        return
    prev = os.environ.get(ENV)
    os.environ[ENV] = "1"
    try:
        yield
    finally:
        if prev is None:
            os.environ.pop(ENV, None)
        else:
            os.environ[ENV] = prev
