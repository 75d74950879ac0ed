"""CPU thread counts: how many threads fastunc's Taichi kernels and torch may use.

Environment:
    FASTUNC_THREADS     threads for Taichi and torch (default: the cores this process may use).

Stage configs (``scr``, ``select``, ``localize``) carry ``threads = 0`` by default, meaning
:func:`num_threads`; :func:`torch_threads` is where that becomes a count. Kept free of Taichi so
that the torch-only stages do not import it.
"""

from __future__ import annotations

import os

import torch

__all__ = ["available_cores", "num_threads", "resolve_threads", "torch_threads"]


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
