"""Colormapped previews and labelled image panels (RGB uint8 in, RGB uint8 out).

Images only: line plots and figures are :mod:`fastunc.plots` (matplotlib).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["colorize", "label", "hstack_panels"]

_CMAPS = {"turbo": cv2.COLORMAP_TURBO, "inferno": cv2.COLORMAP_INFERNO, "viridis": cv2.COLORMAP_VIRIDIS}


def colorize(x: np.ndarray, cmap: str = "turbo", vmin: float | None = None, vmax: float | None = None,
             invalid: np.ndarray | None = None) -> np.ndarray:
    """[H, W] scalar map -> [H, W, 3] uint8 RGB with a fixed or robust (1-99 %) range.

    ``invalid`` pixels (and non-finite ones) are drawn black.
    """
    if cmap not in _CMAPS:
        raise ValueError(f"cmap must be one of {sorted(_CMAPS)}, got {cmap!r}")
    x = np.asarray(x, dtype=np.float64)
    bad = ~np.isfinite(x) if invalid is None else (invalid | ~np.isfinite(x))
    good = x[~bad]
    if vmin is None:
        vmin = float(np.percentile(good, 1)) if good.size else 0.0
    if vmax is None:
        vmax = float(np.percentile(good, 99)) if good.size else 1.0
    u = np.clip((np.nan_to_num(x) - vmin) / max(vmax - vmin, 1e-12), 0, 1)
    img = cv2.applyColorMap((u * 255).astype(np.uint8), _CMAPS[cmap])[..., ::-1].copy()
    img[bad] = 0
    return img


def label(img: np.ndarray, text: str) -> np.ndarray:
    """Draw ``text`` in the top-left corner of an RGB image (copy)."""
    out = np.ascontiguousarray(img).copy()
    scale = max(0.35, out.shape[0] / 400)
    cv2.putText(out, text, (4, int(14 * scale + 4)), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (4, int(14 * scale + 4)), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def hstack_panels(panels: list[tuple[str, np.ndarray]], cols: int | None = None) -> np.ndarray:
    """Labelled RGB panels of equal size in a grid (``cols`` per row, default all in one row)."""
    cols = cols or len(panels)
    imgs = [label(p, t) if t else np.ascontiguousarray(p) for t, p in panels]  # "" = no label
    h, w = imgs[0].shape[:2]
    while len(imgs) % cols:
        imgs.append(np.zeros((h, w, 3), np.uint8))
    rows = [np.concatenate(imgs[i : i + cols], axis=1) for i in range(0, len(imgs), cols)]
    return np.concatenate(rows, axis=0)
