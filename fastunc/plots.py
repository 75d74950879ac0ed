"""Figures (matplotlib): error CDFs, sparsification curves, learning curves, 3-D trajectories.

Every function writes one figure as **PNG and PDF** (``path`` with its suffix replaced by ``.pdf``
next to the ``.png``), atomically, in one house style (:data:`STYLE`, :data:`COLORS`), and returns
the PNG's path.  Figures are made with matplotlib's object API on an Agg canvas (no pyplot, no
global backend switch, safe in threads and on headless machines); fonts are matplotlib's bundled
DejaVu Sans, so the output does not depend on the machine's fonts.

What to plot is decided by the callers (:mod:`fastunc.nerf_eval`, :mod:`fastunc.localize`,
:mod:`fastunc.pipeline`, ``scripts/``); this module only draws.
"""

from __future__ import annotations

import functools
import io
import logging
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .io import atomic_write_bytes

# matplotlib's PDF backend subsets fonts with fontTools, which logs a dozen INFO lines per figure: under
# ``-v`` or a script's INFO logging they would bury the progress lines
logging.getLogger("fontTools").setLevel(logging.WARNING)

__all__ = ["STYLE", "COLORS", "new_figure", "save_figure", "plot_cdf", "plot_sparsification",
           "plot_learning_curve", "plot_trajectory", "plot_reliability", "styled"]

#: Okabe–Ito colours (distinguishable with the common colour-vision deficiencies), in cycle order.
COLORS = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442", "#000000")
#: Grey for references (random ordering, ground truth), not in the cycle.
GREY = "#7f7f7f"

#: matplotlib rcParams of every fastunc figure.
STYLE = {
    "font.family": "DejaVu Sans",
    "font.size": 9.0,
    "axes.titlesize": 10.0,
    "axes.labelsize": 9.0,
    "legend.fontsize": 8.0,
    "xtick.labelsize": 8.0,
    "ytick.labelsize": 8.0,
    "axes.grid": True,
    "grid.color": "#dddddd",
    "grid.linewidth": 0.6,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.prop_cycle": None,  # set below (needs matplotlib's cycler)
    "lines.linewidth": 1.6,
    "legend.frameon": False,
    "figure.dpi": 100.0,
    "savefig.dpi": 150.0,
    "savefig.bbox": "tight",
    "pdf.fonttype": 42,  # TrueType in PDFs: text stays text (searchable, editable)
}


def _rc() -> dict:
    from cycler import cycler

    return {**STYLE, "axes.prop_cycle": cycler(color=list(COLORS))}


def styled(func):
    """Run ``func`` under the house style (matplotlib reads rcParams while it builds artists)."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        import matplotlib

        with matplotlib.rc_context(_rc()):
            return func(*args, **kwargs)

    return wrapper


def new_figure(ncols: int = 1, *, size: tuple[float, float] = (4.6, 3.4), subplot_kw: dict | None = None):
    """A figure with ``ncols`` axes side by side: ``(fig, [axes])``; ``size`` is one panel's, in inches.

    Call it (and draw) inside a :func:`styled` function, so the house style applies.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size[0] * ncols, size[1]), layout="constrained")
    axes = [fig.add_subplot(1, ncols, i + 1, **(subplot_kw or {})) for i in range(ncols)]
    return fig, axes


def save_figure(fig, path: str | Path) -> Path:
    """Write ``fig`` as ``path`` (PNG) and the same name with ``.pdf``, atomically; returns the PNG path."""
    path = Path(path).with_suffix(".png")
    for suffix in (".png", ".pdf"):
        buf = io.BytesIO()
        fig.savefig(buf, format=suffix[1:])
        atomic_write_bytes(path.with_suffix(suffix), buf.getvalue())
    return path


def _check_curve(name: str, x, y, what: str) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()
    if x.shape != y.shape:
        raise ValueError(f"{what}: curve {name!r} has {x.size} x values but {y.size} y values")
    return x, y


def _ecdf(values: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Step-function points ``(x, % <= x)`` of the empirical CDF of ``values`` over ``n`` entries
    (non-finite values count in ``n`` but are never reached: failures keep the curve under 100 %)."""
    finite = np.sort(values[np.isfinite(values)])
    xs = np.concatenate([[0.0], finite])
    ys = 100.0 * np.arange(len(xs)) / max(n, 1)
    return xs, ys


@styled
def plot_cdf(path: str | Path, curves: Mapping[str, tuple[np.ndarray, np.ndarray]], *,
             t_max_cm: float = 20.0, r_max_deg: float = 10.0) -> Path:
    """Cumulative distribution of translation (cm) and rotation (°) errors, one curve per label.

    Args:
        path: output PNG (a PDF is written beside it).
        curves: label -> ``(t_err_m [N], r_err_deg [N])``; ``inf``/NaN entries (queries not
            localized) count in ``N`` but never reach the curve, so it stays under 100 %.
        t_max_cm, r_max_deg: x-axis ranges.
    """
    fig, (ax_t, ax_r) = new_figure(2)
    for label, (t_err, r_err) in curves.items():
        t, r = _check_curve(label, t_err, r_err, "plot_cdf")
        for ax, e in ((ax_t, 100.0 * t), (ax_r, r)):
            xs, ys = _ecdf(e, len(e))
            xs = np.append(xs, max(xs[-1], 1e3 * (t_max_cm + r_max_deg)))  # flat to the right edge
            ax.step(xs, np.append(ys, ys[-1]), where="post", label=label)
    for ax, xmax, name in ((ax_t, t_max_cm, "translation error (cm)"), (ax_r, r_max_deg, "rotation error (°)")):
        ax.set(xlim=(0.0, xmax), ylim=(0.0, 100.0), xlabel=name, ylabel="queries (%)",
               title=f"CDF of {name.split(' (')[0]}")
    if curves:
        ax_t.legend(loc="lower right")
    return save_figure(fig, path)


@styled
def plot_reliability(path: str | Path, confidence, success, bounds: Mapping[str, float] | None = None, *,
                     bins: int = 10) -> Path:
    """Is a localizer's confidence a probability, and do its error bounds hold their share?

    Left: reliability diagram — queries binned by confidence (``bins`` equal-width bins), each bin's
    share of successes against its mean confidence (marker area ∝ count; the diagonal is perfect
    calibration). Right: the share of errors inside the predicted 68 % / 95 % radii (translation,
    rotation) against the nominal share.

    Args:
        confidence: [N] in [0, 1].
        success: [N] bool (within 5 cm / 5°).
        bounds: ``{"t68", "t95", "r68", "r95"}`` shares in % (:func:`fastunc.pose_calibration.bound_coverage`).
    """
    c = np.asarray(confidence, np.float64).ravel()
    y = np.asarray(success, bool).ravel()
    if c.shape != y.shape:
        raise ValueError(f"plot_reliability: {c.size} confidences but {y.size} success flags")
    fig, (ax_c, ax_b) = new_figure(2)
    idx = np.minimum((np.nan_to_num(c) * bins).astype(int), bins - 1)
    xs, ys, ns = [], [], []
    for b in range(bins):
        m = idx == b
        if m.any():
            xs.append(c[m].mean())
            ys.append(100.0 * y[m].mean())
            ns.append(int(m.sum()))
    ax_c.plot([0, 1], [0, 100], color=GREY, lw=1.0, ls="--", label="calibrated")
    if xs:
        ax_c.plot(xs, ys, color=COLORS[0], marker="", lw=1.2)
        ax_c.scatter(xs, ys, s=12 + 200 * np.asarray(ns) / max(ns), color=COLORS[0], zorder=3, label="queries")
    ax_c.set(xlim=(0, 1), ylim=(0, 100), xlabel="predicted confidence", ylabel="within 5 cm, 5° (%)",
             title="confidence reliability")
    ax_c.legend(loc="upper left")
    ax_b.plot([50, 100], [50, 100], color=GREY, lw=1.0, ls="--", label="nominal")
    for i, (name, keys) in enumerate((("translation", ("t68", "t95")), ("rotation", ("r68", "r95")))):
        if bounds and all(k in bounds for k in keys):
            ax_b.plot([68, 95], [bounds[keys[0]], bounds[keys[1]]], marker="o", color=COLORS[i + 1], label=name)
    ax_b.set(xlim=(50, 100), ylim=(0, 100), xlabel="predicted bound (%)", ylabel="errors inside (%)",
             title="error bounds")
    ax_b.legend(loc="lower right")
    return save_figure(fig, path)


@styled
def plot_sparsification(path: str | Path, fractions, panels: Mapping[str, Mapping[str, np.ndarray]], *,
                        reference: str | None = "random", ylabel: str = "normalised RMSE") -> Path:
    """Sparsification curves, one panel per quantity.

    Args:
        path: output PNG (a PDF is written beside it).
        fractions: [S] fraction of pixels removed at each step (x axis, 0..1).
        panels: panel title -> {curve label -> [S] error of the remaining pixels}.
        reference: label of a reference curve (drawn grey, dashed), or None.
        ylabel: y-axis label.
    """
    if not panels:
        raise ValueError("plot_sparsification: no panels")
    fig, axes = new_figure(len(panels))
    for ax, (title, curves) in zip(axes, panels.items()):
        for label, y in curves.items():
            x, y = _check_curve(label, fractions, y, "plot_sparsification")
            style = {"color": GREY, "linestyle": "--"} if label == reference else {}
            ax.plot(x, y, label=label, **style)
        ax.set(xlim=(0.0, 1.0), ylim=(0.0, None), xlabel="fraction of pixels removed", ylabel=ylabel, title=title)
        ax.legend(loc="best")
    return save_figure(fig, path)


@styled
def plot_learning_curve(path: str | Path, curves: Mapping[str, tuple[Sequence[float], Sequence[float]]], *,
                        ylabel: str, title: str, logy: bool = False, xlabel: str = "step",
                        styles: Mapping[str, dict] | None = None) -> Path:
    """Learning curves: one line per label over training steps.

    Args:
        path: output PNG (a PDF is written beside it).
        curves: label -> ``(steps [N], values [N])``; NaN values leave gaps.
        ylabel, title: axis label and title.
        logy: logarithmic y axis (non-positive values are not drawn).
        xlabel: x-axis label.
        styles: label -> matplotlib line keywords (e.g. one colour per arm, one line style per seed);
            labels not in it get the palette's next colour.
    """
    if not curves:
        raise ValueError(f"plot_learning_curve: no curves for {title!r}")
    unknown = sorted(set(styles or {}) - set(curves))
    if unknown:
        raise ValueError(f"plot_learning_curve: styles for labels without a curve: {unknown}")
    fig, (ax,) = new_figure(1, size=(5.2, 3.4))
    for label, (steps, values) in curves.items():
        x, y = _check_curve(label, steps, values, "plot_learning_curve")
        ax.plot(x, np.where(y > 0, y, np.nan) if logy else y, label=label, **(styles or {}).get(label, {}))
    if logy:
        ax.set_yscale("log")
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    if len(curves) > 1:
        ax.legend(loc="best")
    return save_figure(fig, path)


@styled
def plot_trajectory(path: str | Path, c2w_gt: np.ndarray, c2w_est: np.ndarray, ok: np.ndarray, *,
                    up: np.ndarray | None = None, title: str = "camera centres") -> Path:
    """Ground-truth and estimated camera centres in 3-D, with a line from each to its estimate.

    Args:
        path: output PNG (a PDF is written beside it).
        c2w_gt, c2w_est: [N, 4, 4] camera-to-world poses (metres); only the centres are drawn.
        ok: [N] bool, queries with an estimate (the others' estimates are not drawn).
        up: [3] world up direction to draw vertically (default: the ground-truth cameras' up,
            :func:`fastunc.geometry.scene_up`; world +z if they have none).
        title: axes title.
    """
    from matplotlib.ticker import MaxNLocator

    gt = np.asarray(c2w_gt, np.float64).reshape(-1, 4, 4)[:, :3, 3]
    est = np.asarray(c2w_est, np.float64).reshape(-1, 4, 4)[:, :3, 3]
    ok = np.asarray(ok, bool).ravel()
    if not (len(gt) == len(est) == len(ok)):
        raise ValueError(f"plot_trajectory: {len(gt)} ground-truth poses, {len(est)} estimates, {len(ok)} flags")
    if up is None and len(gt):
        from .geometry import scene_up

        try:
            up = scene_up(c2w_gt)
        except ValueError:  # no consistent camera up: draw world z up
            up = None
    R = _up_frame(up)
    g, e = gt @ R.T, est @ R.T
    fig, (ax,) = new_figure(1, size=(5.0, 4.4), subplot_kw={"projection": "3d"})
    if len(g):
        ax.plot(g[:, 0], g[:, 1], g[:, 2], color=GREY, linewidth=1.0, label="ground truth")
        ax.scatter(g[:, 0], g[:, 1], g[:, 2], color=GREY, s=6, depthshade=False)
    if ok.any():
        segs = np.stack([g[ok], e[ok]], 1)
        for s in segs:
            ax.plot(s[:, 0], s[:, 1], s[:, 2], color=COLORS[1], linewidth=0.7, alpha=0.7)
        ax.scatter(e[ok, 0], e[ok, 1], e[ok, 2], color=COLORS[0], s=8, depthshade=False,
                   label=f"estimated ({int(ok.sum())}/{len(ok)} localized)")
    pts = np.concatenate([g, e[ok]]) if len(g) else np.zeros((1, 3))
    lo, hi = pts.min(0), pts.max(0)
    ax.set_box_aspect(np.maximum(hi - lo, 1e-3 * max(float((hi - lo).max()), 1e-3)))
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4))
    ax.set(xlabel="x (m)", ylabel="y (m)", zlabel="up (m)", title=title)
    ax.legend(loc="upper left")
    return save_figure(fig, path)


def _up_frame(up) -> np.ndarray:
    """[3, 3] rotation whose third row is the unit ``up`` (identity for None): world -> plot axes."""
    if up is None:
        return np.eye(3)
    z = np.asarray(up, np.float64).reshape(3)
    z = z / np.linalg.norm(z)
    a = np.eye(3)[int(np.argmin(np.abs(z)))]
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])
