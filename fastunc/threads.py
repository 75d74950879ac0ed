"""CPU thread counts: how many threads fastunc's Taichi kernels and torch may use.

Environment:
    FASTUNC_THREADS     threads for Taichi and torch (default: the cores this process may use).

Stage configs (``scr``, ``select``, ``localize``) carry ``threads = 0`` by default, meaning
:func:`num_threads`; :func:`torch_threads` is where that becomes a count. Kept free of Taichi so
that the torch-only stages do not import it.

Growing units.  Under :mod:`fastunc.sweep`'s ``local`` engine, a unit that may grow (``Unit.grows``:
the torch training stages) is handed the cores that other units free while it runs: the engine
writes the unit's current grant into shared memory (:func:`bind_grant`, in the child), and the
training loop calls :func:`follow_grant` once per step, which sets torch's thread count to it.
Outside that engine :func:`follow_grant` leaves the count alone.
"""

from __future__ import annotations

import os

import torch

__all__ = ["available_cores", "bind_grant", "follow_grant", "num_threads", "resolve_threads", "torch_threads"]

#: (shared int array, slot) when this process runs a unit of the local engine that may grow.
_GRANT: tuple | None = None


def available_cores() -> int:
    """Cores this process may run on (affinity-aware), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def num_threads() -> int:
    """Thread cap used for Taichi and torch: ``$FASTUNC_THREADS`` or the available cores."""
    env = os.environ.get("FASTUNC_THREADS")
    if env:
        try:
            n = int(env)
        except ValueError as e:
            raise ValueError(f"FASTUNC_THREADS must be an integer, got {env!r}") from e
        if n < 1:
            raise ValueError(f"FASTUNC_THREADS must be >= 1, got {n}")
        return n
    return available_cores()


def resolve_threads(n: int) -> int:
    """A stage config's ``threads`` as a count: ``n`` itself, or :func:`num_threads` for 0.

    The one place where "0 = whatever this run may use" becomes a number.
    """
    if int(n) != n or n < 0:
        raise ValueError(f"threads must be an integer >= 0 (0 = FASTUNC_THREADS or the available cores), got {n}")
    return int(n) or num_threads()


def torch_threads(n: int = 0) -> int:
    """Set torch's CPU threads to :func:`resolve_threads` (``n``) and return the count set."""
    n = resolve_threads(n)
    torch.set_num_threads(n)
    return n


def bind_grant(grants, slot: int | None) -> None:
    """Make :func:`follow_grant` read ``grants[slot]`` (a shared ``multiprocessing`` int array the
    local engine writes); ``grants`` or ``slot`` None unbinds."""
    global _GRANT
    _GRANT = None if grants is None or slot is None else (grants, int(slot))


def follow_grant() -> int:
    """Torch's CPU thread count after following the local engine's current grant for this unit.

    Cheap (one shared-memory read): meant to be called once per training step.  Without a bound
    grant (serial runs, Ray, the CLI stages) the count is left as it is.
    """
    if _GRANT is not None:
        n = int(_GRANT[0][_GRANT[1]])
        if n >= 1 and n != torch.get_num_threads():
            torch.set_num_threads(n)
    return torch.get_num_threads()
