"""E-SCRNet: a small SCRNet-style scene coordinate regression network (paper, Sec. III-B).

The paper builds on the regression-only SCRNet of Li et al. 2020 (a VGG-like stack, ~26 M
parameters). Ours keeps its shape — plain 3×3 convolutions, three stride-2 stages, output
stride 8, 1×1 layers at the end — but is sized to train in minutes on two CPU cores:

==========================  =================  ==========  ==============
layer                       out (320×240 in)   params      MMACs / image
==========================  =================  ==========  ==============
conv3×3 s2    3→32           32 × 120 × 160       0.9 k        16.6
conv3×3 s2   32→64           64 ×  60 ×  80      18.5 k        88.5
conv3×3      64→64           64 ×  60 ×  80      36.9 k       177.0
conv3×3 s2   64→128         128 ×  30 ×  40      73.9 k        88.5
conv3×3     128→128         128 ×  30 ×  40     147.6 k       177.0
conv3×3 d2  128→128         128 ×  30 ×  40     147.6 k       177.0
conv3×3 d4  128→128         128 ×  30 ×  40     147.6 k       177.0
conv1×1     128→256         256 ×  30 ×  40      33.0 k        39.3
conv1×1     256→256         256 ×  30 ×  40      65.8 k        78.6
conv1×1     256→C             C ×  30 ×  40     C·257          C·0.31
==========================  =================  ==========  ==============

C = 12 for the evidential head (``[γ, ν, α, β]`` × xyz), 3 for the plain SCRNet baseline.
With the default ``width=32``: 0.675 M parameters and 1.02 GMACs (2.05 GFLOPs) per 320×240
image for the evidential head (0.673 M / 1.02 GMACs for the L1 head; exact numbers from
:func:`count_params`, :func:`count_macs`). Dilations 2 and 4 in the last 3×3 layers widen the
receptive field to 135 px (of a 320×240 input) at no extra cost. One training step of 8 images at
320×240 (forward + backward + Adam, channels-last, 2 threads; ``scripts/bench_scr_step.py``) takes
≈ 0.41 s on a 2-vCPU AMD Zen 4 host and ≈ 0.72 s on a Zen 1 (AVX2) one; at 160×120 ≈ 0.2 s.  The
first measurement here, ≈ 0.18 s at 320×240, was not reproduced (docs/BENCHMARKS.md).  ``width=48``
(1.41 M parameters, 2.16 GMACs) costs ≈ 2.7× the step time of the default; the narrower net was
chosen because a 20-minute budget on shared cores is step-bound.
ReLU everywhere, no normalisation (batches are
small; DSAC*/ACE do the same). The input is an RGB image (0..255, normalised inside); the output
coordinates are relative to the scene centre, in metres, so the γ bias starts at 0; γ is the
raw head output times ``coord_scale`` (the RMS of the training targets about the centre, set by the
trainer), so the head learns O(1) values.

Output cell ``(i, j)`` corresponds to the input pixel ``(v, u) = (8i + 4, 8j + 4)``, whose centre
is at ``(8j + 4.5, 8i + 4.5)`` (pixel centres at ``u + 0.5``); see :meth:`SCRNet.cell_centers`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import Tensor, nn

from .evidential import aleatoric, epistemic, nig_from_raw

__all__ = ["NetConfig", "SCRNet", "count_params", "count_macs"]

#: Per-channel mean / std used to normalise uint8 RGB input (ImageNet statistics).
RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)


@dataclass
class NetConfig:
    """Architecture of :class:`SCRNet` (stored in checkpoints so a net can be rebuilt)."""

    head: str = "evidential"  # "evidential" (12 channels: γ, ν, α, β per xyz) or "l1" (3 channels: γ)
    width: int = 32  # channels of the first stage; the stages use width, 2·width, 4·width
    head_width: int = 256  # channels of the 1×1 layers
    dilations: tuple[int, ...] = (1, 2, 4)  # dilations of the 3×3 layers at stride 8
    coord_scale: float = 1.0  # metres: γ = coord_scale · (raw γ), set to the spread of the training targets

    def __post_init__(self):
        if self.head not in ("evidential", "l1"):
            raise ValueError(f"head: expected 'evidential' or 'l1', got {self.head!r}")
        if self.width < 1 or self.head_width < 1:
            raise ValueError(f"width/head_width must be positive, got {self.width}/{self.head_width}")
        if not self.coord_scale > 0:
            raise ValueError(f"coord_scale must be positive, got {self.coord_scale}")
        self.dilations = tuple(int(d) for d in self.dilations)


def _conv(cin: int, cout: int, k: int = 3, stride: int = 1, dilation: int = 1) -> list[nn.Module]:
    pad = dilation * (k // 2)
    return [nn.Conv2d(cin, cout, k, stride=stride, padding=pad, dilation=dilation), nn.ReLU(inplace=True)]


class SCRNet(nn.Module):
    """Fully convolutional scene coordinate regressor, output stride 8.

    ``forward(image_B3HW)`` returns the raw head ``[B, C, H/8, W/8]``; use :meth:`predict`
    for coordinates and uncertainties.
    """

    OUTPUT_STRIDE = 8

    def __init__(self, cfg: NetConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or NetConfig()
        w = cfg.width
        layers: list[nn.Module] = []
        layers += _conv(3, w, stride=2)
        layers += _conv(w, 2 * w, stride=2) + _conv(2 * w, 2 * w)
        layers += _conv(2 * w, 4 * w, stride=2)
        for d in cfg.dilations:
            layers += _conv(4 * w, 4 * w, dilation=d)
        layers += _conv(4 * w, cfg.head_width, k=1) + _conv(cfg.head_width, cfg.head_width, k=1)
        self.features = nn.Sequential(*layers)
        self.head = nn.Conv2d(cfg.head_width, self.out_channels, 1)
        self.register_buffer("rgb_mean", torch.tensor(RGB_MEAN).view(1, 3, 1, 1) * 255.0, persistent=False)
        self.register_buffer("rgb_std", torch.tensor(RGB_STD).view(1, 3, 1, 1) * 255.0, persistent=False)
        self._init_head()

    @property
    def out_channels(self) -> int:
        return 12 if self.cfg.head == "evidential" else 3

    @property
    def evidential(self) -> bool:
        return self.cfg.head == "evidential"

    def _init_head(self) -> None:
        # γ starts near 0 (the scene centre); ν, α, β start near softplus(0) ≈ 0.69 (moderate evidence).
        nn.init.normal_(self.head.weight, std=1e-3)
        nn.init.zeros_(self.head.bias)

    def normalize(self, image_B3HW: Tensor) -> Tensor:
        """uint8-range RGB ``[B, 3, H, W]`` (float or uint8) → normalised float input."""
        return (image_B3HW.float() - self.rgb_mean) / self.rgb_std

    def forward(self, image_B3HW: Tensor) -> Tensor:
        """Raw head output ``[B, C, H/8, W/8]`` for RGB input in 0..255 ``[B, 3, H, W]``."""
        if image_B3HW.ndim != 4 or image_B3HW.shape[1] != 3:
            raise ValueError(f"image_B3HW: expected [B, 3, H, W], got {tuple(image_B3HW.shape)}")
        H, W = image_B3HW.shape[-2:]
        if H % self.OUTPUT_STRIDE or W % self.OUTPUT_STRIDE:
            raise ValueError(f"image_B3HW: H and W must be multiples of {self.OUTPUT_STRIDE}, got {H}×{W}")
        raw = self.head(self.features(self.normalize(image_B3HW)))
        if self.cfg.coord_scale == 1.0:
            return raw
        # γ in units of the scene's spread: the head then works at O(1) values (Adam steps are
        # scale-free, so an unscaled head needs hundreds of steps just to reach metre-sized outputs)
        return torch.cat([raw[:, :3] * self.cfg.coord_scale, raw[:, 3:]], dim=1)

    @torch.no_grad()
    def predict(self, image_B3HW: Tensor) -> dict[str, Tensor]:
        """Coordinates (relative to the scene centre) and, for the evidential head, uncertainties.

        Returns:
            dict with ``coords`` ``[B, 3, h, w]`` and, if evidential, ``epistemic`` and
            ``aleatoric`` ``[B, 3, h, w]`` (m², per coordinate).
        """
        raw = self(image_B3HW)
        if not self.evidential:
            return {"coords": raw}
        g, v, a, b = nig_from_raw(raw)
        return {"coords": g, "epistemic": epistemic(v, a, b), "aleatoric": aleatoric(a, b)}

    @classmethod
    def cell_centers(cls, h: int, w: int) -> np.ndarray:
        """Pixel positions ``[h, w, 2]`` (x, y; float64) of the output cells' centres."""
        s = cls.OUTPUT_STRIDE
        ys, xs = np.meshgrid(np.arange(h) * s + s // 2 + 0.5, np.arange(w) * s + s // 2 + 0.5, indexing="ij")
        return np.stack([xs, ys], axis=-1)

    def freeze(self, n: int) -> None:
        """Fix the weights and biases of the first ``n`` convolutions (input side; 0 = none): autograd then
        computes no gradient below the first trainable layer, which is what a frozen stem saves."""
        convs = [m for m in self.features if isinstance(m, nn.Conv2d)]
        if not 0 <= n <= len(convs):
            raise ValueError(f"freeze: expected 0..{len(convs)} convolutions, got {n}")
        for m in convs[:n]:
            m.requires_grad_(False)

    def config_dict(self) -> dict:
        d = asdict(self.cfg)
        d["dilations"] = list(d["dilations"])
        return d


def count_params(net: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)


def count_macs(net: SCRNet, hw: tuple[int, int] = (240, 320)) -> int:
    """Multiply-accumulates of one forward pass at input size ``hw`` (convolutions only)."""
    macs = 0

    def hook(mod: nn.Conv2d, _inp, out):
        nonlocal macs
        k = mod.kernel_size[0] * mod.kernel_size[1] * mod.in_channels // mod.groups
        macs += out.numel() * k

    hooks = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, nn.Conv2d)]
    try:
        with torch.no_grad():
            net(torch.zeros(1, 3, *hw))
    finally:
        for h in hooks:
            h.remove()
    return macs
