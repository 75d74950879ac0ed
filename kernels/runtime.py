"""Lazy, once-only Taichi initialisation and the input checks every kernel shares.

Environment:
    FASTUNC_TI_ARCH     ``cpu`` (default) or ``cuda`` / ``vulkan``: the Taichi arch.
    FASTUNC_THREADS     CPU threads for Taichi and torch (default: the cores this process may use;
                        :mod:`fastunc.threads`).
"""

from __future__ import annotations

import logging
import os

import torch

from ..threads import num_threads

log = logging.getLogger(__name__)

_STATE: dict = {"ready": False, "arch": None}


def init_taichi(arch: str | None = None) -> str:
    """Initialise Taichi once (idempotent) and return the arch name in use.

    Sets ``TI_SKIP_VERSION_CHECK=ON`` (Taichi would otherwise try the network), caps Taichi's
    and torch's threads to :func:`num_threads`, and enables Taichi's offline kernel cache.

    Args:
        arch: ``"cpu"``, ``"cuda"`` or ``"vulkan"``; default ``$FASTUNC_TI_ARCH`` or ``"cpu"``.
    """
    arch = (arch or os.environ.get("FASTUNC_TI_ARCH") or "cpu").lower()
    if _STATE["ready"]:
        if arch != _STATE["arch"]:
            raise ValueError(
                f"Taichi already initialised with arch={_STATE['arch']!r}; cannot switch to {arch!r} "
                "in the same process"
            )
        return arch
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    import taichi as ti

    archs = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan}
    if arch not in archs:
        raise ValueError(f"arch must be one of {sorted(archs)}, got {arch!r}")
    n = num_threads()
    torch.set_num_threads(n)
    # fast_math off: the marcher's count and write passes must round identically
    kwargs = dict(arch=archs[arch], offline_cache=True, log_level=ti.WARN, default_fp=ti.f32, fast_math=False)
    if arch == "cpu":
        kwargs["cpu_max_num_threads"] = n
    ti.init(**kwargs)
    _STATE.update(ready=True, arch=arch)
    log.info("taichi initialised: arch=%s threads=%d", arch, n)
    return arch


def kernel_device() -> torch.device:
    """The torch device whose tensors the initialised Taichi arch reads without copies."""
    return torch.device("cuda") if _STATE.get("arch") == "cuda" else torch.device("cpu")


def check_tensor(
    name: str,
    t,
    *,
    dtype: torch.dtype | tuple[torch.dtype, ...] | None = None,
    shape: tuple | None = None,
    ndim: int | None = None,
    device: torch.device | None = None,
) -> torch.Tensor:
    """Validate a kernel argument; raise ``ValueError`` naming it. Never copies.

    Args:
        name: argument name used in the message.
        t: the value to check.
        dtype: allowed dtype(s).
        shape: expected shape; ``None`` entries match any size.
        ndim: expected number of dimensions (when ``shape`` is not given).
        device: expected device (default: the device of the kernel backend, checked by caller).
    """
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if dtype is not None:
        allowed = dtype if isinstance(dtype, tuple) else (dtype,)
        if t.dtype not in allowed:
            names = " or ".join(str(d).replace("torch.", "") for d in allowed)
            raise ValueError(f"{name} must have dtype {names}, got {str(t.dtype).replace('torch.', '')}")
    if shape is not None:
        ok = t.dim() == len(shape) and all(s is None or s == a for s, a in zip(shape, t.shape))
        if not ok:
            want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
            raise ValueError(f"{name} must have shape {want}, got {list(t.shape)}")
    elif ndim is not None and t.dim() != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {list(t.shape)}")
    if device is not None and t.device.type != device.type:
        raise ValueError(f"{name} must be on device {device.type}, got {t.device.type}")
    if not t.is_contiguous():
        raise ValueError(f"{name} must be contiguous (call .contiguous() first)")
    return t


def check_backend(backend: str) -> str:
    """Return ``backend`` if it is ``"taichi"`` or ``"torch"``; raise ``ValueError`` otherwise."""
    if backend not in ("taichi", "torch"):
        raise ValueError(f"backend must be 'taichi' or 'torch', got {backend!r}")
    return backend


def check_packed_info(packed_info: torch.Tensor, n_samples: int) -> None:
    """Raise ``ValueError`` unless every ray's ``(start, count)`` lies inside ``[0, n_samples]``."""
    if packed_info.shape[0] == 0:
        return
    start, count = packed_info[:, 0].long(), packed_info[:, 1].long()
    if bool((start < 0).any() or (count < 0).any() or ((start + count) > n_samples).any()):
        raise ValueError(f"packed_info has (start, count) pairs outside the {n_samples} packed samples")
