"""E-SCRNet's learning-rate schedule: 1-cycle LR cycles with warm restarts, each ended when a validation
signal stops improving, within a cap (the fixed schedule).

The cap is :func:`fastunc.scr_train.cycles`: a first cycle of ``steps`` steps, then ``restarts`` warm
restarts of ``restart × steps``. A lower-is-better validation value (the trainer's: the median
scene-coordinate error on training-split frames the batches never hold, :mod:`fastunc.scr_train`) is
observed every ``steps_i / OBSERVATIONS`` steps of cycle ``i``; what it decides depends on the rule.

``"cap"``: each cycle's LR is the 1-cycle :func:`lr_factor` of its progress (cosine decay over all of its
steps); the validation value is a report.

``"plateau"``: each cycle's LR is :func:`wsd_factor` — warm up, hold the peak, then decay over the last
``anneal`` share of the steps — and

* **plateau**: once a cycle is past :data:`PLATEAU_START` of its steps (and, in the first cycle, 0.1
  past its L1 warm-up, whose switch of losses moves the value), its best value not improved by a
  relative ``tol`` over ``patience`` observations calls its plateau: the decay starts there and runs
  ``anneal × steps_i`` steps, then the cycle ends (a cosine cycle has no plateau to find before its LR
  is low: its validation error falls until its last steps);
* **restarts**: at a cycle's end the next cycle of the cap runs, except that a restart whose end value
  is not ``tol`` better than the previous cycle's end is the last.

The rule ``"cap"`` (or no validation frames) runs the whole cap, as before the rule existed. The
state (:meth:`Schedule.state_dict`) is checkpointed, so a resumed run takes the same decisions.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

__all__ = ["RULES", "PLATEAU_START", "OBSERVATIONS", "lr_factor", "wsd_factor", "Cycle", "Schedule"]

#: ``stop`` rules: "plateau" (ends cycles on the validation plateau, within the cap) or "cap" (the fixed schedule).
RULES = ("plateau", "cap")
#: Share of a cycle's steps before which no plateau is called (its LR is still near the peak).
PLATEAU_START = 0.3
#: Validation observations per cycle (every ``steps_i // OBSERVATIONS`` steps, at least 10).
OBSERVATIONS = 20


def lr_factor(progress: float) -> float:
    """1-cycle schedule: linear warm-up over the first 5 %, cosine decay to 1 % of the peak (a
    :func:`wsd_factor` whose decay starts where the warm-up ends)."""
    return wsd_factor(progress, 0.05)


def wsd_factor(progress: float, decay_from: float) -> float:
    """Warm-up, stable, decay: linear warm-up over the first 5 %, the peak until ``decay_from``, then a
    cosine decay to 1 % of the peak at progress 1."""
    if progress < 0.05:
        return 0.1 + 0.9 * progress / 0.05
    if progress < decay_from:
        return 1.0
    p = min(1.0, (progress - decay_from) / max(1e-9, 1.0 - decay_from))
    return 0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * p))


@dataclass
class Cycle:
    """One LR cycle: ``start`` step, nominal ``steps``; ``plateau`` = the step its plateau was called
    (then ``plateau_progress`` = its progress there and ``anneal_steps`` = the compressed rest);
    ``end`` step, ``val_end`` = the validation value there and ``reason`` ("plateau", "steps")."""

    start: int
    steps: int
    plateau: int | None = None
    plateau_progress: float = 0.0
    anneal_steps: int = 0
    best: float = math.inf
    since_best: int = 0
    end: int | None = None
    val_end: float | None = None
    reason: str = ""


@dataclass
class Schedule:
    """The LR cycles of one training (see the module docstring).

    ``lengths``: the cap's cycle lengths (:func:`cycles`); ``rule``: one of :data:`RULES`;
    ``first_start``: the first cycle's plateau start (``max(PLATEAU_START, l1_warmup + 0.1)``);
    ``validated``: whether a validation value will be observed (False: the rule acts as "cap").
    """

    lengths: list[int]
    rule: str = "plateau"
    patience: int = 4
    tol: float = 0.01
    anneal: float = 0.15
    first_start: float = PLATEAU_START
    validated: bool = True
    done: list[Cycle] = field(default_factory=list)  # finished cycles
    cycle: Cycle | None = None  # the running one
    stopped: str = ""  # why training ended: "plateau", "cap", "restart gained under tol", "budget" ("" while it runs)

    def __post_init__(self):
        if self.rule not in RULES:
            raise ValueError(f"stop: expected one of {RULES}, got {self.rule!r}")
        if self.cycle is None and not self.done:
            self.cycle = Cycle(start=0, steps=int(self.lengths[0]))

    @property
    def index(self) -> int:
        """0-based index of the running cycle: the number of finished ones (:attr:`current_index` once over)."""
        return len(self.done)

    @property
    def current(self) -> Cycle:
        """The running cycle, or the last one once training is over."""
        return self.cycle if self.cycle is not None else self.done[-1]

    @property
    def current_index(self) -> int:
        """0-based index of :attr:`current`."""
        return self.index if self.cycle is not None else self.index - 1

    @property
    def active(self) -> bool:
        """Whether the plateau rule is in force (rule "plateau" with validation frames)."""
        return self.rule == "plateau" and self.validated

    def interval(self) -> int:
        """Steps between validation observations in the running cycle."""
        return max(10, self.cycle.steps // OBSERVATIONS)

    def due(self, step: int) -> bool:
        """Whether the validation value is to be observed after ``step`` steps (under either rule: with
        "cap" it is a report)."""
        return self.validated and step > self.cycle.start and (step - self.cycle.start) % self.interval() == 0

    def progress(self, step: int) -> float:
        """How far the running cycle is at ``step``, 0..1 (compressed after its plateau)."""
        c = self.cycle
        if c.plateau is not None:
            return min(1.0, c.plateau_progress + (1.0 - c.plateau_progress) * (step - c.plateau) / c.anneal_steps)
        return (step - c.start) / c.steps

    def factor(self, progress: float) -> float:
        """The LR factor of the running cycle at ``progress`` (:meth:`progress`, or the trainer's
        budget-driven one): :func:`lr_factor` under "cap", :func:`wsd_factor` under "plateau", its decay
        from the plateau's progress or from ``1 − anneal``."""
        if not self.active:
            return lr_factor(progress)
        c = self.cycle
        return wsd_factor(progress, c.plateau_progress if c.plateau is not None else 1.0 - self.anneal)

    def observe(self, step: int, value: float) -> bool:
        """Record the validation ``value`` at ``step``; True when this observation called the plateau."""
        c = self.cycle
        p = self.progress(step)
        start = self.first_start if self.index == 0 else PLATEAU_START
        if not self.active or c.plateau is not None or p < start or not math.isfinite(value):
            return False
        if value < c.best * (1.0 - self.tol):
            c.best, c.since_best = float(value), 0
            return False
        c.since_best += 1
        if c.since_best < self.patience or p >= 1.0 - self.anneal:  # (past 1 − anneal the decay runs anyway)
            return False
        c.plateau, c.plateau_progress = step, p
        c.anneal_steps = max(1, min(int(round(self.anneal * c.steps)), c.start + c.steps - step))
        return True

    def end_cycle(self, step: int, value: float | None) -> bool:
        """The running cycle ended at ``step`` with validation ``value`` (None: not measured); starts
        the next cycle and returns True, or returns False when training is over (:attr:`stopped` says why)."""
        c = self.cycle
        c.end, c.val_end = step, value
        c.reason = "plateau" if c.plateau is not None else "steps"
        self.done.append(c)
        self.cycle = None
        if self.index >= len(self.lengths):  # the cap's last cycle: ended by its plateau, or its steps
            self.stopped = "plateau" if c.reason == "plateau" else "cap"
            return False
        if self.active and len(self.done) >= 2 and value is not None and self.done[-2].val_end is not None \
                and value > self.done[-2].val_end * (1.0 - self.tol):
            self.stopped = "restart gained under tol"
            return False
        self.cycle = Cycle(start=step, steps=int(self.lengths[self.index]))
        return True

    def resume_legacy(self, cycle: int, start: int) -> None:
        """State of a checkpoint from before the plateau rule (it saved only its ``cycle`` index and that
        cycle's ``start`` step): the earlier cycles ran their cap steps in full."""
        self.done = [Cycle(start=sum(self.lengths[:i]), steps=self.lengths[i], end=sum(self.lengths[:i + 1]),
                           reason="steps") for i in range(cycle)]
        self.cycle, self.stopped = Cycle(start=start, steps=self.lengths[cycle]), ""

    def stop_budget(self, step: int, value: float | None) -> None:
        """Training stopped by its wall-clock budget at ``step`` (inside the running cycle)."""
        if self.cycle is not None:
            c = self.cycle
            c.end, c.val_end, c.reason = step, value, "budget"
            self.done.append(c)
            self.cycle = None
        self.stopped = "budget"

    def resume(self, step: int) -> None:
        """A checkpoint of a finished training resumed at ``step`` (with a cap that may have grown): its
        last cycle reopens if the budget stopped it or its cap steps grew; else the cap's next cycle starts
        if the cap (or the budget) ended it; else there is nothing left to run (:attr:`cycle` stays None)."""
        if self.cycle is not None or not self.done:
            return
        i, last = len(self.done) - 1, self.done[-1]
        if i >= len(self.lengths):
            return
        if last.reason == "budget" or (last.reason == "steps" and last.steps < self.lengths[i]):
            self.done.pop()
            last.end, last.val_end, last.reason, last.steps = None, None, "", int(self.lengths[i])
            self.cycle = last
        elif self.stopped in ("cap", "plateau", "budget") and len(self.done) < len(self.lengths):
            self.cycle = Cycle(start=step, steps=int(self.lengths[len(self.done)]))
        if self.cycle is not None:
            self.stopped = ""

    def summary(self) -> dict:
        """Why and where training stopped: ``{"rule", "stopped", "steps", "cycles": [{start, end, steps (cap),
        reason, plateau, val_end}]}`` (JSON-ready)."""
        cycles = self.done + ([self.cycle] if self.cycle is not None else [])
        return {"rule": self.rule if self.validated else f"{self.rule} (no validation frames: cap)",
                "stopped": self.stopped, "steps": cycles[-1].end if cycles and cycles[-1].end is not None else None,
                "cap_steps": int(sum(self.lengths)),
                "cycles": [{"start": c.start, "end": c.end, "cap_steps": c.steps, "reason": c.reason,
                            "plateau": c.plateau, "val_end": c.val_end} for c in cycles]}

    def state_dict(self) -> dict:
        """The decision state (JSON-ready) for a checkpoint."""
        return {"done": [asdict(c) for c in self.done], "cycle": asdict(self.cycle) if self.cycle else None,
                "stopped": self.stopped}

    def load_state_dict(self, state: dict) -> None:
        self.done = [Cycle(**c) for c in state["done"]]
        self.cycle = Cycle(**state["cycle"]) if state["cycle"] else None
        self.stopped = state["stopped"]
