"""The clock that wall-clock budgets read, replaceable so that tests do not depend on the host's speed.

Stages that stop on a time budget (E-SCRNet training's ``minutes``) read :func:`now`, which is
``time.perf_counter`` unless a test installs another clock with :func:`use_clock`: a
:class:`TickClock` advances by a fixed step on every reading, so a budget of ``B`` seconds is spent
after ``B / step`` readings, the same count on an idle laptop and on a loaded CI host.
"""

from __future__ import annotations

import contextlib
import time
from typing import Callable

__all__ = ["TickClock", "now", "use_clock"]

_clock: Callable[[], float] = time.perf_counter


def now() -> float:
    """Seconds on the current clock (``time.perf_counter`` by default; only differences mean anything)."""
    return _clock()


@contextlib.contextmanager
def use_clock(clock: Callable[[], float]):
    """Make :func:`now` read ``clock`` inside the block (restored afterwards)."""
    global _clock
    prev, _clock = _clock, clock
    try:
        yield clock
    finally:
        _clock = prev


class TickClock:
    """A clock that advances ``step`` seconds at every reading (starting from 0); ``readings`` counts them."""

    def __init__(self, step: float):
        if not step > 0:
            raise ValueError(f"TickClock: step must be > 0, got {step}")
        self.step, self.t, self.readings = float(step), 0.0, 0

    def __call__(self) -> float:
        self.readings += 1
        self.t += self.step
        return self.t
