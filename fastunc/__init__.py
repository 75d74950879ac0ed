"""fastunc: uncertainty-aware visual localization with a CPU-fast U-NeRF.

Conventions (fixed once for the whole package; loaders convert at the edges):

* poses are camera-to-world 4x4 matrices, OpenCV camera axes (x right, y down, z forward), metres;
* depth images hold z-depth (along the optical axis) in metres; 0 marks invalid pixels;
* a ray sample's parameter ``t`` is distance along a *unit* direction (``t = z / d_z``);
* pixel centres are at ``(u + 0.5, v + 0.5)``;
* quaternions in pose files are in TUM order ``qx qy qz qw``.
"""

import os as _os

# torch's CPU allocator backs large tensors with 2 MiB transparent huge pages when this is set
# (it reads it once, at its first allocation, so it only helps when fastunc is imported before
# torch allocates). A training step allocates ~100 MB of fresh buffers; with 4 KiB pages their
# page faults showed up as a third of the CPU time (docs/BENCHMARKS.md). Set it to 0 to opt out.
_os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")


def _keep_freed_buffers() -> None:
    """glibc serves allocations over its mmap threshold with fresh mmaps and returns them on free,
    so every per-step buffer of a few MB is page-faulted (and zeroed by the kernel) again on each
    use. Raising the mmap and trim thresholds keeps freed memory in the heap for reuse (measured on
    a 2^20-sample composite: allocating and touching 28 MB 2.9 ms -> 0.2 ms). Process-wide, like
    the setting above; ``FASTUNC_MALLOC_TUNE=0`` opts out; a no-op off glibc."""
    if _os.environ.get("FASTUNC_MALLOC_TUNE", "1") == "0":
        return
    try:
        import ctypes

        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    mallopt(M_MMAP_THRESHOLD, 256 << 20)  # allocations up to 256 MiB come from the heap ...
    mallopt(M_TRIM_THRESHOLD, 512 << 20)  # ... and up to 512 MiB of freed heap top is kept


_keep_freed_buffers()

__version__ = "0.1.0"

__all__ = ["__version__", "Localizer", "PoseEstimate"]


def __getattr__(name: str):
    """``from fastunc import Localizer`` without importing torch for ``fastunc --help``."""
    if name in ("Localizer", "PoseEstimate"):
        from . import localizer

        return getattr(localizer, name)
    raise AttributeError(f"module 'fastunc' has no attribute {name!r}")
