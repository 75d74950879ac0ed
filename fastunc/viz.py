"""Colormapped previews and labelled panels (OpenCV drawing; RGB uint8 in, RGB uint8 out)."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["colorize", "label", "hstack_panels", "plot_curves"]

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


def plot_curves(curves: list[tuple[str, np.ndarray, np.ndarray, tuple[int, int, int]]], *, title: str,
                xlabel: str, ylabel: str, size: tuple[int, int] = (640, 420), xlim=None, ylim=None) -> np.ndarray:
    """A simple line plot: ``curves`` = [(name, x, y, rgb)]; returns [H, W, 3] uint8 RGB."""
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    x0, y0, x1, y1 = 60, 46, W - 20, H - 45  # title on the first text line, y label on the second
    xs = np.concatenate([c[1] for c in curves])
    ys = np.concatenate([c[2] for c in curves])
    xlim = xlim or (float(np.nanmin(xs)), float(np.nanmax(xs)))
    ylim = ylim or (float(np.nanmin(ys)), float(np.nanmax(ys)) + 1e-12)

    def px(x, y):
        u = x0 + (np.asarray(x) - xlim[0]) / max(xlim[1] - xlim[0], 1e-12) * (x1 - x0)
        v = y1 - (np.asarray(y) - ylim[0]) / max(ylim[1] - ylim[0], 1e-12) * (y1 - y0)
        return np.stack([u, v], -1).astype(np.int32)

    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    for k in range(5):
        fx = xlim[0] + k / 4 * (xlim[1] - xlim[0])
        fy = ylim[0] + k / 4 * (ylim[1] - ylim[0])
        u, _ = px(fx, ylim[0])
        _, v = px(xlim[0], fy)
        cv2.line(img, (int(u), y1), (int(u), y1 + 4), (0, 0, 0), 1)
        cv2.putText(img, f"{fx:.3g}", (int(u) - 14, y1 + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.line(img, (x0 - 4, int(v)), (x0, int(v)), (0, 0, 0), 1)
        cv2.putText(img, f"{fy:.3g}", (2, int(v) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for i, (name, x, y, color) in enumerate(curves):
        pts = px(x, y)
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, color, 2, cv2.LINE_AA)
        # legend in the lower-left corner, where sparsification and CDF curves rarely go
        cv2.putText(img, name, (x0 + 10, y1 - 10 - 18 * (len(curves) - 1 - i)), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    color, 1, cv2.LINE_AA)
    cv2.putText(img, title, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, ((x0 + x1) // 2 - 40, H - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (4, y0 - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img  # drawn in RGB order
