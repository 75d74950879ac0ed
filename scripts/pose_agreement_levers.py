#!/usr/bin/env python
"""Do RGB pose failures show in how subsets of a query's correspondences agree? (issue 38's levers)

    python scripts/pose_agreement_levers.py NET SCENE [--queries 500] [--field FIT] [--json PATH]

For every test query of SCENE (evenly spaced, at the net's downscale) the net's confident 60 % of cells are
solved with RANSAC-PnP as ``fastunc localize`` does (:func:`fastunc.pose_solvers.ransac_pnp`), and beside the
measures the localizer has (inlier count, the Gauss–Newton covariance's radii, the inliers' epistemic and
aleatoric uncertainty) these candidate levers are computed:

* ``halves``: the inliers split at the median pixel x (and y), each half refined from the estimate (LM): the
  larger pose distance between the halves, in units of 5 cm / 5°;
* ``independent_halves``: a separate RANSAC on each image half of the confident cells;
* ``all_vs_confident``: RANSAC on all cells against the confident cells' pose;
* ``jackknife``: each image quadrant's inliers left out in turn, refined from the estimate: the largest move;
* ``residual_px``: RMS reprojection residual of the inliers;
* with ``--field FIT`` (the U-NeRF run the net's views came from), render-and-compare: the field renders the
  estimate at 80 x 60 (moved into the field's world, coloured by its nearest training frames' transform) and
  ``render_l1`` is the mean |render - query| over opaque pixels, ``render_ncc`` their grey-level correlation.

Failure = not localized or over 5 cm / 5°. Each lever's failure-detection AUROC is rank-based (no calibration
needed). ``ceiling``: a logistic model of all measures, fitted by 5-fold cross-validation *on the test queries
themselves* (never done by the localizer): what the measures could reach if the calibration queries were exactly
like the queries. Writes JSON (per-query records and the table) and prints the table.
"""

import argparse
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from fastunc import metrics
from fastunc.geometry import invert_pose, pose_errors
from fastunc.localizer import Localizer
from fastunc.pose_calibration import raw_measures
from fastunc.pose_solvers import pnp_covariance, ransac_pnp, select_correspondences
from fastunc.scene import load_spaced
from fastunc.scr_predict import predict_frame


def _refine(p3, p2, K, c2w):
    w2c = invert_pose(c2w)
    rvec, tvec = cv2.solvePnPRefineLM(p3, p2, K, None, cv2.Rodrigues(w2c[:3, :3])[0], w2c[:3, 3].reshape(3, 1).copy())
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return invert_pose(T)


def _units(a, b) -> float:
    """Pose distance in units of the success thresholds: max(Δt / 5 cm, ΔR / 5°)."""
    r, t = pose_errors(a, b)
    return max(float(t) / 0.05, float(r) / 5.0)


#: render-and-compare's image size (W, H)
RENDER_WH = (80, 60)


def render_measures(field, fr, c2w: np.ndarray) -> dict:
    """``render_l1`` and ``render_ncc`` of the estimate ``c2w`` [4, 4] (scene world) of frame ``fr``;
    ``field``: ``(model, grid, fit config, checkpoint)`` of :func:`fastunc.fit.load_run`."""
    from fastunc.frame_corrections import nearest_appearance, transfer_to_world
    from fastunc.unerf import render_image

    model, grid, fcfg, ck = field
    moved = transfer_to_world(fcfg, ck, c2w[None], "field")
    app = nearest_appearance(fcfg, ck, c2w[None], "scene")
    W, H = RENDER_WH
    K = fr.K.copy()
    K[0] *= W / fr.hw[1]
    K[1] *= H / fr.hw[0]
    out = render_image(model, grid, fcfg.march, K, c2w if moved is None else moved[0], H, W, backend=fcfg.backend)
    rgb = out["rgb"] if app is None else np.clip(np.einsum("ij,hwj->hwi", app[0][0], out["rgb"]) + app[1][0], 0, 1)
    q = cv2.resize(fr.rgb, (W, H), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    m = out["opacity"] > 0.5
    if m.sum() < 10:
        return {"render_l1": 1.0, "render_ncc": -1.0}
    a = cv2.cvtColor(rgb.astype(np.float32), cv2.COLOR_RGB2GRAY)[m]
    b = cv2.cvtColor(q, cv2.COLOR_RGB2GRAY)[m]
    a, b = a - a.mean(), b - b.mean()
    return {"render_l1": float(np.abs(rgb - q)[m].mean()),
            "render_ncc": float((a * b).sum() / (np.sqrt((a * a).sum() * (b * b).sum()) + 1e-9))}


def query_record(loc: Localizer, fr, field=None) -> dict:
    cfg = loc.cfg
    pnp = dict(reproj_px=cfg.reproj_px, iterations=cfg.iterations, confidence=cfg.confidence,
               min_inliers=cfg.min_inliers, seed=cfg.seed)
    pred = predict_frame(loc.net, fr.rgb, loc.ckpt["center"])
    K = fr.K.astype(np.float64)
    C = pred["coords"].reshape(-1, 3).astype(np.float64)
    P = pred["pixels"].reshape(-1, 2).astype(np.float64)
    epi, ale = pred["epistemic"].mean(-1).ravel(), pred["aleatoric"].mean(-1).ravel()
    sel = select_correspondences(epi, cfg.keep, "confident")
    res = ransac_pnp(P[sel], C[sel], K, **pnp)
    rec = {"name": fr.name, "ok": bool(res.ok), "n_corr": int(len(sel)), "inliers": int(res.inliers.sum())}
    if not res.ok:
        return rec
    rec["r_err_deg"], rec["t_err_m"] = (float(x) for x in pose_errors(res.c2w, fr.c2w))
    inl = sel[np.flatnonzero(res.inliers)]
    p3, p2 = C[inl], P[inl]
    w2c = invert_pose(res.c2w)
    cam = p3 @ w2c[:3, :3].T + w2c[:3, 3]
    z = np.maximum(cam[:, 2], 1e-3)
    cov, _ = pnp_covariance(p2, p3, K, res.c2w, np.sqrt(ale[inl] * (K[0, 0] / z) ** 2 + cfg.sigma_px ** 2))
    rec.update(raw_measures(cov))
    proj = cam[:, :2] / z[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    rec["residual_px"] = float(np.sqrt(np.mean(np.sum((proj - p2) ** 2, 1))))
    rec["epistemic"], rec["aleatoric"] = float(epi[inl].mean()), float(ale[inl].mean())
    halves = []
    for ax in (0, 1):
        a = p2[:, ax] < np.median(p2[:, ax])
        if a.sum() >= 6 and (~a).sum() >= 6:
            halves.append(_units(_refine(p3[a], p2[a], K, res.c2w), _refine(p3[~a], p2[~a], K, res.c2w)))
    rec["halves"] = max(halves, default=math.nan)
    left = P[sel][:, 0] < np.median(P[sel][:, 0])
    parts = [ransac_pnp(P[sel][m], C[sel][m], K, **pnp) for m in (left, ~left)]
    rec["independent_halves"] = _units(parts[0].c2w, parts[1].c2w) if all(p.ok for p in parts) else 100.0
    every = ransac_pnp(P, C, K, **pnp)
    rec["all_vs_confident"] = _units(every.c2w, res.c2w) if every.ok else 100.0
    q = (p2[:, 0] >= np.median(p2[:, 0])).astype(int) + 2 * (p2[:, 1] >= np.median(p2[:, 1]))
    rec["jackknife"] = max((_units(_refine(p3[q != k], p2[q != k], K, res.c2w), res.c2w)
                            for k in range(4) if (q != k).sum() >= 6), default=math.nan)
    if field is not None:
        rec.update(render_measures(field, fr, res.c2w))
    return rec


def auroc(fail: np.ndarray, confidence: np.ndarray) -> float:
    """Failure-detection AUROC of a score (higher = more confident; NaN = least confident)."""
    return metrics.auroc(np.where(np.isfinite(confidence), -confidence, np.inf), fail)


def _logistic(X, y, l2=1e-2, iters=50):
    A = np.c_[X, np.ones(len(X))]
    w = np.zeros(A.shape[1])
    for _ in range(iters):  # Newton's method
        p = 1.0 / (1.0 + np.exp(-A @ w))
        w -= np.linalg.solve(A.T @ (A * (p * (1 - p))[:, None]) + l2 * np.eye(len(w)), A.T @ (p - y) + l2 * w)
    return w


#: lever -> (record key, sign): the confidence is sign * log(value)
LEVERS = {"inliers (DSAC*/ACE)": ("inliers", 1), "covariance t68": ("t68_raw_m", -1),
          "covariance r68": ("r68_raw_deg", -1), "epistemic": ("epistemic", -1), "aleatoric": ("aleatoric", -1),
          "residual_px": ("residual_px", -1), "halves": ("halves", -1), "independent_halves": ("independent_halves", -1),
          "all_vs_confident": ("all_vs_confident", -1), "jackknife": ("jackknife", -1)}


#: render-and-compare levers (with ``--field``): (record key, sign); NCC enters as it is, L1 as a log
RENDER_LEVERS = {"render_l1": ("render_l1", -1), "render_ncc": ("render_ncc", 1)}


def _percentiles(x: np.ndarray) -> list[float]:
    return np.percentile(x, [10, 25, 50, 75, 90]).round(2).tolist() if len(x) else []


def analyse(recs: list[dict]) -> dict:
    """Each lever's AUROC and the cross-validated ceiling (needs failures and successes among ``recs``)."""
    ok = np.array([r["ok"] for r in recs])
    fail = np.array([not r["ok"] or r["t_err_m"] > 0.05 or r["r_err_deg"] > 5.0 for r in recs])
    feats = {}
    levers = {**LEVERS, **(RENDER_LEVERS if any("render_l1" in r for r in recs) else {})}
    for name, (key, sign) in levers.items():
        v = np.array([r.get(key, math.nan) for r in recs], float)
        feats[name] = sign * (v if key == "render_ncc" else np.log(np.maximum(v, 1e-6)))
    table = {name: auroc(fail, f) for name, f in feats.items()}
    X = np.stack(list(feats.values()), 1)
    m = ok & np.isfinite(X).all(1)
    Xm, y = (X[m] - X[m].mean(0)) / X[m].std(0), fail[m].astype(float)
    idx = np.random.default_rng(0).permutation(len(y))
    score = np.zeros(len(y))
    for f in np.array_split(idx, 5):
        w = _logistic(Xm[np.setdiff1d(idx, f)], y[np.setdiff1d(idx, f)])
        score[f] = -(np.c_[Xm[f], np.ones(len(f))] @ w)
    t = np.array([r.get("t_err_m", math.inf) for r in recs]) * 100
    return {"n_queries": len(recs), "failures": int(fail.sum()), "not_localized": int((~ok).sum()),
            "failure_t_err_cm_p10_25_50_75_90": _percentiles(t[fail & ok]),
            "success_t_err_cm_p10_25_50_75_90": _percentiles(t[~fail]),
            "auroc": table, "ceiling_cv_logistic_on_the_test_queries": auroc(fail[m], score)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("net", help="E-SCRNet run or pipeline folder")
    ap.add_argument("scene", help="scene whose test split are the queries")
    ap.add_argument("--queries", type=int, default=500)
    ap.add_argument("--field", help="U-NeRF fit run: add the render-and-compare levers")
    ap.add_argument("--json", default="pose_agreement_levers.json")
    args = ap.parse_args(argv)
    from fastunc.bench import machine_info

    field = None
    if args.field:
        from fastunc.fit import load_run
        from fastunc.kernels.runtime import init_taichi

        init_taichi()
        field = load_run(args.field)
    loc = Localizer.load(args.net, calibrate=False)
    frames = load_spaced(args.scene, "test", args.queries, downscale=int(loc.ckpt["train_config"]["downscale"]))
    t0 = time.perf_counter()
    recs = [query_record(loc, fr, field) for fr in frames]
    out = {"machine": machine_info(), "net": str(loc.net_dir), "scene": args.scene, "field": args.field, **analyse(recs),
           "seconds": time.perf_counter() - t0, "records": recs}
    Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    print("| lever | failure-detection AUROC |\n|---|---:|")
    for k, v in out["auroc"].items():
        print(f"| {k} | {v:.3f} |")
    print(f"| all of them, logistic, 5-fold CV on the test queries (ceiling) | "
          f"{out['ceiling_cv_logistic_on_the_test_queries']:.3f} |")
    print(f"failures {out['failures']} of {out['n_queries']}; failures' t_err p10..p90 "
          f"{out['failure_t_err_cm_p10_25_50_75_90']} cm -> {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
