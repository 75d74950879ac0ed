"""Image and uncertainty metrics: PSNR, sparsification curves, AUSE, Spearman correlation, and the
failure-detection metrics of a localizer's confidence (AUROC, precision against coverage).

AUSE (area under the sparsification error) follows Bayes' Rays / CF-NeRF: remove the pixels
with the highest predicted uncertainty in steps of fraction ``f``; the RMSE of what remains,
normalised by the RMSE of all pixels, is the sparsification curve. The oracle curve removes
pixels by their true error. AUSE = mean over ``f`` of (curve - oracle) (trapezoid on
``f`` in [0, 1 - 1/steps]); 0 for a perfect ordering, about the oracle's area for a random one.
"""

from __future__ import annotations

import numpy as np

__all__ = ["psnr", "affine_psnr", "sparsification_curve", "ause", "spearman", "auroc", "precision_coverage",
           "COVERAGES"]


def psnr(pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR in dB of images in [0, 1] (optionally over ``mask`` pixels)."""
    d = (np.asarray(pred, np.float64) - np.asarray(target, np.float64)) ** 2
    if mask is not None:
        d = d[mask]
    mse = float(d.mean())
    return float("inf") if mse == 0 else -10.0 * np.log10(mse)


def affine_psnr(pred: np.ndarray, target: np.ndarray) -> float:
    """PSNR after the least-squares affine colour map of ``pred`` onto ``target`` (3×3 matrix + offset,
    fitted over all pixels of the image, result clipped to [0, 1]).

    ``pred``, ``target``: [H, W, 3] in [0, 1].  An exposure or white-balance difference between a
    render and its ground truth costs raw PSNR but not this one, so the two tell exposure errors from
    geometry and detail errors (nerfacto / NeRF-W evaluate the same way for appearance codes)."""
    x = np.asarray(pred, np.float64).reshape(-1, 3)
    y = np.asarray(target, np.float64).reshape(-1, 3)
    X = np.concatenate([x, np.ones((len(x), 1))], 1)  # [P, 4]
    M, *_ = np.linalg.lstsq(X, y, rcond=None)  # [4, 3]
    return psnr(np.clip(X @ M, 0.0, 1.0), y)


def sparsification_curve(sq_error: np.ndarray, order_key: np.ndarray, steps: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """RMSE of the pixels kept after removing, highest ``order_key`` first, fractions f = k/steps.

    Args:
        sq_error: [P] squared errors per pixel.
        order_key: [P] removal key (uncertainty; or the error itself for the oracle).
        steps: number of fractions (0, 1/steps, ..., (steps-1)/steps).

    Returns:
        fractions [steps], normalised RMSE [steps] (1 at f = 0).
    """
    e = np.asarray(sq_error, np.float64).ravel()
    k = np.asarray(order_key, np.float64).ravel()
    if e.shape != k.shape or e.size == 0:
        raise ValueError(f"sparsification_curve: sq_error and order_key must be same-size non-empty, got {e.shape}, {k.shape}")
    order = np.argsort(-k, kind="stable")  # highest key removed first
    e_sorted = e[order]
    # mean of the remaining suffix e_sorted[n_removed:]
    suffix_sum = np.cumsum(e_sorted[::-1])[::-1]
    n = e.size
    fr = np.arange(steps) / steps
    removed = np.floor(fr * n).astype(int)
    remaining = n - removed
    rmse = np.sqrt(suffix_sum[removed] / remaining)
    full = np.sqrt(suffix_sum[0] / n)
    return fr, rmse / max(full, 1e-30)


def ause(sq_error: np.ndarray, uncertainty: np.ndarray, steps: int = 100) -> dict:
    """AUSE of ``uncertainty`` w.r.t. ``sq_error`` [P], with curves (see module docstring)."""
    fr, curve = sparsification_curve(sq_error, uncertainty, steps)
    _, oracle = sparsification_curve(sq_error, sq_error, steps)
    gap = curve - oracle
    area = float(np.trapezoid(gap, fr) / (fr[-1] - fr[0])) if steps > 1 else float(gap[0])
    return {"ause": area, "fractions": fr, "curve": curve, "oracle": oracle}


def _ranks(x: np.ndarray) -> np.ndarray:
    """Average 0-based ranks (ties share the mean rank)."""
    _, inv, counts = np.unique(np.asarray(x, np.float64).ravel(), return_inverse=True, return_counts=True)
    avg = np.cumsum(counts) - (counts - 1) / 2.0 - 1.0
    return avg[inv]


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two same-size arrays."""
    ra, rb = _ranks(a), _ranks(b)
    ra -= ra.mean()
    rb -= rb.mean()
    den = np.sqrt((ra * ra).sum() * (rb * rb).sum())
    return float((ra * rb).sum() / den) if den > 0 else 0.0


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve: the probability that a random positive scores above a random
    negative (ties count one half; Mann–Whitney U / (n₊ n₋)); NaN without both classes.

    Args:
        score: [N] higher = more likely positive (e.g. ``1 − confidence`` for failures).
        positive: [N] bool labels.
    """
    s = np.asarray(score, np.float64).ravel()
    y = np.asarray(positive, bool).ravel()
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = _ranks(s) + 1.0
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


#: Coverages at which :func:`precision_coverage` reports the precision.
COVERAGES = (0.25, 0.5, 0.75, 1.0)


def precision_coverage(confidence: np.ndarray, success: np.ndarray, coverages=COVERAGES) -> dict:
    """Precision of the most confident queries against the share kept (the Map-free benchmark's curve).

    Queries are sorted by ``confidence`` (descending; ties keep input order); keeping the first
    ``k`` of ``N`` is coverage ``k / N`` and its precision is their share of ``success``.

    Returns:
        ``{"precision_at": {"25": p, ...} (%), "auc": mean precision over k = 1..N (%), "coverage":
        [N] k/N, "precision": [N] (%)}``; NaNs for no queries.
    """
    c = np.asarray(confidence, np.float64).ravel()
    ok = np.asarray(success, bool).ravel()
    n = len(c)
    if n == 0:
        return {"precision_at": {f"{100 * q:g}": float("nan") for q in coverages}, "auc": float("nan"),
                "coverage": np.zeros(0), "precision": np.zeros(0)}
    order = np.argsort(-c, kind="stable")
    prec = 100.0 * np.cumsum(ok[order]) / np.arange(1, n + 1)
    at = {f"{100 * q:g}": float(prec[max(1, int(np.ceil(q * n))) - 1]) for q in coverages}
    return {"precision_at": at, "auc": float(prec.mean()), "coverage": np.arange(1, n + 1) / n, "precision": prec}
