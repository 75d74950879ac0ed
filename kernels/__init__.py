"""Taichi kernels of U-NeRF (installed as ``fastunc.kernels``).

Each op has three faces:

* a public function that validates its inputs (``ValueError`` naming the argument) and
  dispatches on ``backend="taichi" | "torch"``;
* a private ``torch.autograd.Function`` whose forward calls the ``*_fwd`` Taichi kernel and whose
  backward calls the hand-written ``*_bwd`` kernel;
* a pure-PyTorch twin with the same signature (``*_torch``), the test oracle and fallback.

Taichi is initialised lazily on first kernel use (see :mod:`fastunc.kernels.runtime`).
"""

from .composite import composite, composite_torch, transmittance_cutoff
from .encoding import HashGridConfig, hash_encode, hash_encode_torch
from .march import OccupancyGrid, PackedSamples, march_rays, march_rays_torch, truncate_samples
from .runtime import init_taichi

__all__ = [
    "HashGridConfig",
    "OccupancyGrid",
    "PackedSamples",
    "composite",
    "composite_torch",
    "hash_encode",
    "hash_encode_torch",
    "init_taichi",
    "march_rays",
    "march_rays_torch",
    "transmittance_cutoff",
    "truncate_samples",
]
