"""Localization with (E-)SCRNet: RANSAC-PnP on the most confident correspondences (paper, Sec. IV).

Per query image the net predicts a scene coordinate per output cell (stride 8); each cell
centre pixel and its coordinate form a 2D–3D correspondence. With the evidential head every
correspondence has an epistemic uncertainty ``β / (ν (α − 1))`` (mean over xyz); the modes are

* ``confident``: the ``keep`` fraction with the lowest uncertainty (paper: 60 %),
* ``uncertain``: the other ``1 − keep`` (the paper's control experiment, Table V),
* ``all``: every cell (the only mode for the plain SCRNet baseline).

Pose (``solver``):

* ``pnp`` (RGB queries, the paper's and the default): OpenCV ``solvePnPRansac`` with AP3P minimal
  hypotheses, then Levenberg–Marquardt refinement (``solvePnPRefineLM``) on the inliers, re-scored
  and refined once more (:func:`ransac_pnp`).
* ``kabsch`` (RGB-D queries, ``--rgbd``; beyond the paper): the query's depth is back-projected at
  the same cell centres (camera frame), and RANSAC over 3-point rigid fits
  (:func:`fastunc.geometry.rigid_fit_batched`) between those points and the predicted world
  coordinates finds the camera-to-world pose directly; inliers are within ``inlier_m`` metres; a
  Kabsch fit on all inliers is re-scored and refitted once more (:func:`ransac_kabsch`). Cells with
  invalid query depth (0) drop out.
Errors (DESIGN.md): rotation error = angle of ``R_est R_gtᵀ``; translation error = distance of
camera centres (:func:`fastunc.geometry.pose_errors`).

``fastunc localize SCR_RUN SCENE`` writes to ``--out``::

    poses.txt      estimated camera-to-world poses of the localized frames (poses.txt format)
    errors.tsv     per frame: errors, inliers, correspondences, times
    report.md/.json  the summary (median/mean errors, accuracy at 2/5/10 cm·°, coordinate L1, times)
    cdf.png/.pdf   cumulative distribution of translation and rotation errors (fastunc.plots)
    trajectory.png/.pdf  ground-truth and estimated camera centres in 3-D
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from .geometry import backproject, invert_pose, pose_errors, rigid_fit_batched
from .io import atomic_write_json, atomic_write_text
from .plots import plot_cdf, plot_trajectory
from .poses import write_poses
from .progress import progress_bar
from .scr_data import STRIDE, frame_targets, load_frames
from .scr_predict import load_checkpoint, predict_frame
from .threads import torch_threads

__all__ = [
    "LocalizeConfig",
    "query_frames",
    "PnPResult",
    "MODES",
    "select_correspondences",
    "ransac_pnp",
    "SOLVERS",
    "ransac_kabsch",
    "summarize_errors",
    "learning_curve_point",
    "run_localize",
    "register_cli",
]

log = logging.getLogger(__name__)

MODES = ("confident", "all", "uncertain")
#: Pose solvers: RANSAC-PnP on RGB queries, RANSAC-Kabsch on RGB-D queries.
SOLVERS = ("pnp", "kabsch")
#: Accuracy thresholds reported: (cm, degrees).
THRESHOLDS = ((2.0, 2.0), (5.0, 5.0), (10.0, 10.0))


@dataclass
class LocalizeConfig:
    """``fastunc localize``."""

    run: str  # SCR run folder or checkpoint
    scene: str  # scene folder
    out: str = ""  # output folder ("" = RUN/localize-SPLIT-MODE, with "-rgbd" appended for solver kabsch)
    split: str = "test"  # queries
    every: int = 1  # every K-th query frame
    keep: float = 0.6  # fraction of correspondences kept in mode "confident"
    mode: str = "confident"  # confident | all | uncertain
    solver: str = "pnp"  # pnp (RGB queries) | kabsch (RGB-D queries: rigid fit to the query's depth)
    reproj_px: float = 5.0  # RANSAC inlier threshold, pixels (of the net's input image), solver pnp
    inlier_m: float = 0.05  # RANSAC inlier threshold, metres (3-D distance), solver kabsch (BENCHMARKS.md)
    iterations: int = 1000  # max RANSAC iterations
    confidence: float = 0.999  # RANSAC early-stop confidence
    min_inliers: int = 10  # fewer inliers: the frame counts as not localized
    seed: int = 0  # OpenCV RNG seed (set before each query)
    threads: int = 0  # torch CPU threads (0 = FASTUNC_THREADS or the available cores)
    plots: bool = True

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode: expected one of {MODES}, got {self.mode!r}")
        if not 0.0 < self.keep <= 1.0:
            raise ValueError(f"keep: expected a fraction in (0, 1], got {self.keep}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver: expected one of {SOLVERS}, got {self.solver!r}")
        if self.reproj_px <= 0 or self.inlier_m <= 0 or self.iterations < 1:
            raise ValueError(f"reproj_px/inlier_m/iterations must be positive, got "
                             f"{self.reproj_px}/{self.inlier_m}/{self.iterations}")


@dataclass
class PnPResult:
    """RANSAC pose outcome (either solver). ``c2w`` [4, 4] (identity if not ``ok``), ``inliers`` [N] bool."""

    ok: bool
    c2w: np.ndarray
    inliers: np.ndarray
    seconds: float


def select_correspondences(unc_N: np.ndarray | None, keep: float, mode: str) -> np.ndarray:
    """Indices of the correspondences used by ``mode`` (see module docstring).

    Args:
        unc_N: [N] uncertainty per correspondence (lower = more confident); ``None`` only for ``all``.
        keep: fraction for ``confident`` (``uncertain`` takes the complement).
        mode: ``confident`` | ``all`` | ``uncertain``.
    """
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    if mode == "all":
        return np.arange(len(unc_N)) if unc_N is not None else slice(None)
    if unc_N is None:
        raise ValueError(f"mode {mode!r} needs uncertainties: the checkpoint has no evidential head (use mode 'all')")
    order = np.argsort(unc_N, kind="stable")
    k = int(math.ceil(keep * len(order)))
    return order[:k] if mode == "confident" else order[k:]


def ransac_pnp(pts2d_N2: np.ndarray, pts3d_N3: np.ndarray, K: np.ndarray, *, reproj_px: float = 5.0,
               iterations: int = 1000, confidence: float = 0.999, min_inliers: int = 10,
               seed: int = 0) -> PnPResult:
    """Camera-to-world pose from 2D–3D correspondences: AP3P RANSAC + LM refinement on inliers.

    Args:
        pts2d_N2: [N, 2] pixel positions (x, y), pixel centres at ``u + 0.5``.
        pts3d_N3: [N, 3] world points (m).
        K: [3, 3] intrinsics of the image the pixels refer to.
        reproj_px: inlier threshold (pixels).
        iterations, confidence: RANSAC limits.
        min_inliers: fewer inliers → ``ok = False``.
        seed: OpenCV RNG seed.

    Returns:
        :class:`PnPResult`.
    """
    # The pixels and K share one convention (centres at u + 0.5), so they go to OpenCV unchanged.
    p2 = np.ascontiguousarray(pts2d_N2, np.float64).reshape(-1, 2)
    Kcv = np.asarray(K, np.float64)
    p3 = np.ascontiguousarray(pts3d_N3, np.float64).reshape(-1, 3)
    if len(p2) != len(p3):
        raise ValueError(f"ransac_pnp: {len(p2)} pixels but {len(p3)} points")
    none = PnPResult(False, np.eye(4), np.zeros(len(p2), bool), 0.0)
    finite = np.isfinite(p3).all(1) & np.isfinite(p2).all(1)
    if finite.sum() < max(4, min_inliers):
        return none
    idx = np.flatnonzero(finite)
    t0 = time.perf_counter()
    cv2.setRNGSeed(int(seed))
    ok, rvec, tvec, inl = cv2.solvePnPRansac(p3[idx], p2[idx], Kcv, None, iterationsCount=int(iterations),
                                             reprojectionError=float(reproj_px), confidence=float(confidence),
                                             flags=cv2.SOLVEPNP_AP3P)
    inliers = np.zeros(len(p2), bool)
    if not ok or inl is None or len(inl) < min_inliers:
        none.seconds = time.perf_counter() - t0
        return none
    sel = idx[inl.ravel()]
    for _ in range(2):  # refine on the inliers, re-score, refine again
        rvec, tvec = cv2.solvePnPRefineLM(p3[sel], p2[sel], Kcv, None, rvec, tvec)
        proj, _ = cv2.projectPoints(p3[idx], rvec, tvec, Kcv, None)
        good = np.linalg.norm(proj.reshape(-1, 2) - p2[idx], axis=1) < reproj_px
        if good.sum() < min_inliers:
            break
        sel = idx[good]
    seconds = time.perf_counter() - t0
    inliers[sel] = True
    w2c = np.eye(4)
    w2c[:3, :3] = cv2.Rodrigues(rvec)[0]
    w2c[:3, 3] = tvec.ravel()
    return PnPResult(bool(inliers.sum() >= min_inliers), invert_pose(w2c), inliers, seconds)


def _distinct_triplets(rng: np.random.Generator, n: int, b: int) -> np.ndarray:
    """[b, 3] int: ``b`` uniformly drawn triplets of distinct indices in ``[0, n)``, ``n >= 3``."""
    i = rng.integers(0, n, b)
    j = rng.integers(0, n - 1, b)
    j += j >= i
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    k = rng.integers(0, n - 2, b)
    k += k >= lo
    k += k >= hi
    return np.stack([i, j, k], 1)


def _ransac_iterations(inlier_frac: float, confidence: float, sample: int, cap: int) -> int:
    """Hypotheses needed to draw one all-inlier ``sample`` with probability ``confidence``."""
    p_good = inlier_frac ** sample
    if p_good >= 1.0:
        return 1
    if p_good <= 0.0:
        return cap
    return min(cap, int(math.ceil(math.log(1.0 - confidence) / math.log(1.0 - p_good))))


def ransac_kabsch(cam_N3: np.ndarray, world_N3: np.ndarray, *, inlier_m: float = 0.05, iterations: int = 1000,
                  confidence: float = 0.999, min_inliers: int = 10, seed: int = 0, batch: int = 64) -> PnPResult:
    """Camera-to-world pose from 3D–3D correspondences: 3-point rigid-fit RANSAC + Kabsch refinement.

    Hypotheses are drawn ``batch`` at a time (vectorised fits and scoring) until the best one's
    inlier fraction ``w`` says enough were drawn (``log(1 − confidence) / log(1 − w³)``, at most
    ``iterations``). The best hypothesis's inliers (``||R p_cam + t − p_world|| < inlier_m``) are
    refitted with Kabsch, re-scored and refitted once more.

    Args:
        cam_N3: [N, 3] camera-frame points (OpenCV axes, m), e.g. the query's back-projected depth
            (:func:`fastunc.geometry.backproject`); NaN rows (invalid depth) are ignored.
        world_N3: [N, 3] world points (m) of the same cells, e.g. predicted scene coordinates.
        inlier_m: inlier threshold (3-D distance, m).
        iterations, confidence: RANSAC limits.
        min_inliers: fewer inliers → ``ok = False``.
        seed: seed of the hypothesis sampler (numpy).
        batch: hypotheses fitted and scored at once.

    Returns:
        :class:`PnPResult` (``c2w`` maps ``cam_N3`` onto ``world_N3``).
    """
    pc = np.asarray(cam_N3, np.float64).reshape(-1, 3)
    pw = np.asarray(world_N3, np.float64).reshape(-1, 3)
    if len(pc) != len(pw):
        raise ValueError(f"ransac_kabsch: {len(pc)} camera points (cam_N3) but {len(pw)} world points (world_N3)")
    if inlier_m <= 0 or iterations < 1 or batch < 1:
        raise ValueError(f"ransac_kabsch: inlier_m/iterations/batch must be positive, got {inlier_m}/{iterations}/{batch}")
    t0 = time.perf_counter()
    none = PnPResult(False, np.eye(4), np.zeros(len(pc), bool), 0.0)
    idx = np.flatnonzero(np.isfinite(pc).all(1) & np.isfinite(pw).all(1))
    n = len(idx)
    if n < max(3, min_inliers):
        none.seconds = time.perf_counter() - t0
        return none
    c, w = pc[idx], pw[idx]
    thr2 = float(inlier_m) ** 2

    def inliers_of(T_B44):  # [B, n] bool
        res = c @ np.swapaxes(T_B44[:, :3, :3], -1, -2) + T_B44[:, None, :3, 3] - w
        return np.einsum("bnk,bnk->bn", res, res) < thr2

    rng = np.random.default_rng(seed)
    best_T, best_n, drawn, needed = None, 0, 0, int(iterations)
    while drawn < needed:
        b = min(batch, needed - drawn)
        tri = _distinct_triplets(rng, n, b)
        T, ok = rigid_fit_batched(c[tri], w[tri])
        counts = np.where(ok, inliers_of(T).sum(1), -1)
        j = int(np.argmax(counts))
        if counts[j] > best_n:
            best_T, best_n = T[j], int(counts[j])
            needed = _ransac_iterations(best_n / n, confidence, 3, int(iterations))
        drawn += b
    if best_T is None or best_n < max(3, min_inliers):
        none.seconds = time.perf_counter() - t0
        return none
    T, good = best_T, inliers_of(best_T[None])[0]
    for _ in range(2):  # refit on the inliers, re-score, refit again
        T_new, ok = rigid_fit_batched(c[good][None], w[good][None])
        if not ok[0]:
            break
        good_new = inliers_of(T_new)[0]
        if good_new.sum() < min_inliers:
            break
        T, good = T_new[0], good_new
    inliers = np.zeros(len(pc), bool)
    inliers[idx[good]] = True
    return PnPResult(bool(good.sum() >= min_inliers), T, inliers, time.perf_counter() - t0)


def summarize_errors(t_err_m: np.ndarray, r_err_deg: np.ndarray) -> dict[str, float]:
    """Median / mean errors (cm, °) and accuracies (% under 2/5/10 cm and °) of N queries.

    Frames that were not localized carry ``inf`` errors: they count in the median and accuracies
    (as failures) and are left out of the means (``n_failed`` says how many).
    """
    t_cm = np.asarray(t_err_m, np.float64) * 100.0
    r = np.asarray(r_err_deg, np.float64)
    ok = np.isfinite(t_cm) & np.isfinite(r)
    n = len(t_cm)
    out = {
        "n_queries": n,
        "n_failed": int(n - ok.sum()),
        "median_t_cm": float(np.median(t_cm)) if n else float("nan"),
        "median_r_deg": float(np.median(r)) if n else float("nan"),
        "mean_t_cm": float(t_cm[ok].mean()) if ok.any() else float("nan"),
        "mean_r_deg": float(r[ok].mean()) if ok.any() else float("nan"),
    }
    for tc, td in THRESHOLDS:
        out[f"acc_{tc:g}cm_{td:g}deg"] = float(100.0 * np.mean((t_cm < tc) & (r < td))) if n else float("nan")
    return out


# ----------------------------------------------------------------------------------------------
# the stage


def localize_frames(net, ckpt: dict, frames, cfg: LocalizeConfig, *, progress: bool = True) -> list[dict]:
    """Localize each frame; returns one record per frame (errors, pose, counts, timings).
    ``ckpt`` needs only ``center``; ``progress=False`` hides the bar (learning-curve points)."""
    records = []
    for fr in progress_bar(frames, desc=f"localize ({cfg.mode}, {cfg.solver})", unit="query", disable=not progress):
        t0 = time.perf_counter()
        pred = predict_frame(net, fr.rgb, ckpt["center"])
        t_net = time.perf_counter() - t0
        h, w = pred["coords"].shape[:2]
        coords_N3 = pred["coords"].reshape(-1, 3)
        pix_N2 = pred["pixels"].reshape(-1, 2)
        unc_N = pred["epistemic"].mean(-1).ravel() if "epistemic" in pred else None
        sel = select_correspondences(unc_N, cfg.keep, cfg.mode)
        if cfg.solver == "kabsch":
            # the query's depth at the cell centres (pixel 8i + 4 has centre 8i + 4.5, as in pred["pixels"])
            cam_N3 = backproject(fr.depth, fr.K)[STRIDE // 2::STRIDE, STRIDE // 2::STRIDE][:h, :w].reshape(-1, 3)[sel]
            n_corr = int(np.isfinite(cam_N3).all(1).sum())  # cells with valid query depth
            res = ransac_kabsch(cam_N3, coords_N3[sel], inlier_m=cfg.inlier_m, iterations=cfg.iterations,
                                confidence=cfg.confidence, min_inliers=cfg.min_inliers, seed=cfg.seed)
        else:
            n_corr = int(len(coords_N3[sel]))
            res = ransac_pnp(pix_N2[sel], coords_N3[sel], fr.K, reproj_px=cfg.reproj_px, iterations=cfg.iterations,
                             confidence=cfg.confidence, min_inliers=cfg.min_inliers, seed=cfg.seed)
        t_total = time.perf_counter() - t0
        gt = frame_targets(fr, np.zeros(3))
        gt_cells = gt.coords[STRIDE // 2::STRIDE, STRIDE // 2::STRIDE][:h, :w]
        valid = np.isfinite(gt_cells).all(-1)
        l1 = float(np.abs(pred["coords"] - gt_cells)[valid].sum(-1).mean()) if valid.any() else float("nan")
        if res.ok:
            r_err, t_err = (float(x) for x in pose_errors(res.c2w, fr.c2w))
        else:
            r_err, t_err = math.inf, math.inf
        records.append({
            "name": fr.name, "ok": res.ok, "t_err_m": t_err, "r_err_deg": r_err,
            "n_corr": n_corr, "n_inliers": int(res.inliers.sum()),
            "coord_l1_m": l1, "net_s": t_net, "ransac_s": res.seconds, "total_s": t_total,
            "c2w_est": res.c2w, "c2w_gt": np.asarray(fr.c2w, np.float64),
        })
    return records


def learning_curve_point(net, center, frames) -> dict:
    """One point of a training's learning curve (:data:`fastunc.scr_train.CurvePoint`): localize
    ``frames`` with ``net`` (in eval mode; confident 60 % for the evidential head, all cells for L1)
    given the scene centre ``center`` [3]: ``median_t_cm``, ``median_r_deg``, ``acc_5cm_5deg`` (%)
    and ``coord_l1_m`` (mean L1 of the predicted scene coordinates over valid cells)."""
    lc = LocalizeConfig(run="", scene="", mode="confident" if net.evidential else "all", plots=False)
    with torch.no_grad():
        recs = localize_frames(net, {"center": center}, frames, lc, progress=False)
    s = summarize_errors(np.array([r["t_err_m"] for r in recs]), np.array([r["r_err_deg"] for r in recs]))
    return {"median_t_cm": s["median_t_cm"], "median_r_deg": s["median_r_deg"], "acc_5cm_5deg": s["acc_5cm_5deg"],
            "coord_l1_m": float(np.nanmean([r["coord_l1_m"] for r in recs]))}


def query_frames(cfg: LocalizeConfig, ckpt: dict):
    """The query frames of ``cfg.split`` at the downscale the checkpoint's net was trained at
    (the resolution its scene coordinates and intrinsics refer to)."""
    return load_frames(cfg.scene, cfg.split, cfg.every, int(ckpt["train_config"]["downscale"]))


def run_localize(cfg: LocalizeConfig, *, frames=None) -> dict:
    """Localize the queries of ``cfg.split``; writes the outputs listed in the module docstring.

    Args:
        cfg: the stage config.
        frames: already loaded query frames (at the checkpoint's downscale) to reuse across runs;
            ``None`` loads ``cfg.split`` of ``cfg.scene``.

    Returns:
        the report dict (also written as ``report.json``); ``report["curves"]`` is left out of the file
        and holds the error arrays ``(t_err_m, r_err_deg)`` for plots.
    """
    torch_threads(cfg.threads)
    net, ckpt = load_checkpoint(cfg.run)
    if cfg.mode != "all" and not net.evidential:
        raise ValueError(f"{cfg.run}: mode {cfg.mode!r} needs the evidential head; this is an L1 SCRNet (use --mode all)")
    if frames is None:
        frames = query_frames(cfg, ckpt)
    rgbd = "-rgbd" if cfg.solver == "kabsch" else ""
    out = Path(cfg.out) if cfg.out else Path(cfg.run) / f"localize-{cfg.split}-{cfg.mode}{rgbd}"
    out.mkdir(parents=True, exist_ok=True)
    recs = localize_frames(net, ckpt, frames, cfg)

    t_err = np.array([r["t_err_m"] for r in recs])
    r_err = np.array([r["r_err_deg"] for r in recs])
    ok = np.array([r["ok"] for r in recs])
    summary = summarize_errors(t_err, r_err)
    summary.update({
        "mean_coord_l1_m": float(np.nanmean([r["coord_l1_m"] for r in recs])),
        "ransac_ms_mean": 1e3 * float(np.mean([r["ransac_s"] for r in recs])),
        "ransac_ms_median": 1e3 * float(np.median([r["ransac_s"] for r in recs])),
        "net_ms_mean": 1e3 * float(np.mean([r["net_s"] for r in recs])),
        "query_ms_mean": 1e3 * float(np.mean([r["total_s"] for r in recs])),
        "mean_correspondences": float(np.mean([r["n_corr"] for r in recs])),
        "mean_inliers": float(np.mean([r["n_inliers"] for r in recs])),
    })
    report = {"config": asdict(cfg), "solver": cfg.solver, "checkpoint_step": int(ckpt["step"]),
              "loss": ckpt["train_config"]["loss"], "summary": summary,
              "frames": [{k: v for k, v in r.items() if not k.startswith("c2w")} for r in recs]}
    if ok.any():
        write_poses(out / "poses.txt", np.stack([r["c2w_est"] for r in recs if r["ok"]]),
                    names=[r["name"] for r in recs if r["ok"]])
    rows = ["name\tok\tt_err_cm\tr_err_deg\tn_corr\tn_inliers\tcoord_l1_m\tnet_ms\transac_ms"]
    rows += [f"{r['name']}\t{int(r['ok'])}\t{100 * r['t_err_m']:.3f}\t{r['r_err_deg']:.4f}\t{r['n_corr']}\t"
             f"{r['n_inliers']}\t{r['coord_l1_m']:.4f}\t{1e3 * r['net_s']:.1f}\t{1e3 * r['ransac_s']:.1f}"
             for r in recs]
    atomic_write_text(out / "errors.tsv", "\n".join(rows) + "\n")
    atomic_write_json(out / "report.json", report)
    atomic_write_text(out / "report.md", _report_md(cfg, report))
    if cfg.plots:
        plot_cdf(out / "cdf.png", {f"{report['loss']}, {cfg.mode}": (t_err, r_err)})
        plot_trajectory(out / "trajectory.png", np.stack([r["c2w_gt"] for r in recs]),
                        np.stack([r["c2w_est"] for r in recs]), ok)
    report["curves"] = (t_err, r_err)
    log.info("localize %s (%s): median %.1f cm / %.2f°, %.1f %% under 5 cm/5°, RANSAC %.1f ms → %s", cfg.mode,
             cfg.solver, summary["median_t_cm"], summary["median_r_deg"], summary["acc_5cm_5deg"], summary["ransac_ms_mean"], out)
    return report


def _report_md(cfg: LocalizeConfig, report: dict) -> str:
    s = report["summary"]
    lines = [
        f"# Localization report: {Path(cfg.scene).name}, split `{cfg.split}`",
        "",
        f"- checkpoint: `{cfg.run}` ({report['loss']} loss, step {report['checkpoint_step']})",
        f"- mode: **{cfg.mode}**" + (f" (keep {cfg.keep:.0%})" if cfg.mode != "all" else ""),
        (f"- RANSAC (solver `kabsch`, RGB-D query): 3-point rigid fits + Kabsch refinement, threshold "
         f"{100 * cfg.inlier_m:g} cm, ≤ {cfg.iterations} iterations" if cfg.solver == "kabsch" else
         f"- RANSAC (solver `pnp`, RGB query): AP3P + LM refinement, threshold {cfg.reproj_px:g} px, "
         f"≤ {cfg.iterations} iterations"),
        f"- queries: {s['n_queries']} ({s['n_failed']} not localized)",
        "",
        "| metric | value |",
        "| --- | --- |",
        f"| median translation / rotation error | {s['median_t_cm']:.2f} cm, {s['median_r_deg']:.2f}° |",
        f"| mean translation / rotation error | {s['mean_t_cm']:.2f} cm, {s['mean_r_deg']:.2f}° |",
    ]
    for tc, td in THRESHOLDS:
        lines.append(f"| queries under {tc:g} cm, {td:g}° | {s[f'acc_{tc:g}cm_{td:g}deg']:.1f} % |")
    lines += [
        f"| mean scene-coordinate L1 distance | {s['mean_coord_l1_m']:.3f} m |",
        f"| correspondences / inliers per query | {s['mean_correspondences']:.0f} / {s['mean_inliers']:.0f} |",
        f"| RANSAC time per query (mean, median) | {s['ransac_ms_mean']:.1f} ms, {s['ransac_ms_median']:.1f} ms |",
        f"| net forward per query | {s['net_ms_mean']:.1f} ms |",
        f"| total localization time per query | {s['query_ms_mean']:.1f} ms |",
        "",
    ]
    return "\n".join(lines)


def _localize_cmd(args: argparse.Namespace) -> int:
    run_localize(LocalizeConfig(run=args.run, scene=args.scene, out=args.out or "", split=args.split,
                                every=args.every, keep=args.keep, mode=args.mode, reproj_px=args.reproj_px,
                                solver="kabsch" if args.rgbd else "pnp", inlier_m=args.inlier_m,
                                iterations=args.iterations, seed=args.seed, threads=args.threads,
                                plots=not args.no_plots))
    return 0


def register_cli(subparsers) -> None:
    """``fastunc localize SCR_RUN SCENE``."""
    d = LocalizeConfig(run="", scene="")
    p = subparsers.add_parser("localize", help="RANSAC-PnP (or, --rgbd, RANSAC-Kabsch) localization of query "
                                               "frames with an SCR run")
    p.add_argument("run", metavar="SCR_RUN", help="SCR run folder or checkpoint")
    p.add_argument("scene", metavar="SCENE", help="scene folder")
    p.add_argument("--split", default=d.split)
    p.add_argument("--every", type=int, default=d.every)
    p.add_argument("--keep", type=float, default=d.keep, help="fraction kept in mode confident (default %(default)s)")
    p.add_argument("--mode", choices=MODES, default=d.mode)
    p.add_argument("--reproj-px", type=float, default=d.reproj_px, help="RANSAC-PnP inlier threshold (px)")
    p.add_argument("--rgbd", action="store_true",
                   help="RGB-D queries: RANSAC rigid fit (Kabsch) of the predicted scene coordinates to the query's "
                        "back-projected depth instead of PnP")
    p.add_argument("--inlier-m", type=float, default=d.inlier_m,
                   help="RANSAC-Kabsch inlier threshold (m) with --rgbd (default %(default)s)")
    p.add_argument("--iterations", type=int, default=d.iterations)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads (default 0: FASTUNC_THREADS or the cores)")
    p.add_argument("--out", help="output folder (default SCR_RUN/localize-SPLIT-MODE, + -rgbd with --rgbd)")
    p.add_argument("--no-plots", action="store_true")
    p.set_defaults(func=_localize_cmd)
