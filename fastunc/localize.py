"""Localization with (E-)SCRNet: poses of query images, each with how far to trust it.

Per query image the net predicts a scene coordinate per output cell (stride 8); each cell centre
pixel and its coordinate form a 2D–3D correspondence. With the evidential head every correspondence
has an epistemic uncertainty ``β / (ν (α − 1))`` (mean over xyz); ``mode`` picks the correspondences
(:func:`fastunc.pose_solvers.select_correspondences`: the paper's most ``confident`` 60 %, ``all``, or
the ``uncertain`` rest) and ``solver`` the pose (:mod:`fastunc.pose_solvers`: RANSAC-PnP on RGB
queries, the paper's; RANSAC-Kabsch against the query's depth with ``--rgbd``).

Beyond the paper every pose carries a *confidence* (probability of being within 5 cm / 5°) and
error bounds (σ_t, σ_R, radii holding 68 / 95 % of the errors, a 6×6 covariance): the Gauss–Newton
covariance of the refined pose on its inliers, weighted by the evidential head's aleatoric variance,
calibrated with the other raw measures on posed images the net never trained on and that are not
queried (:mod:`fastunc.pose_calibration`; the fit is cached as ``NET/calibration-SOLVER.json``).

Queries: a scene's split (``fastunc localize MAP SCENE --split test``; ground truth from the scene),
or any images (``fastunc localize MAP photo.jpg photos/ 'shots/*.png'``): no pose or depth needed;
a ``NAME.pose.txt`` beside ``NAME[.color].png`` is taken as ground truth, a ``NAME.depth.png``
(uint16 mm) as depth with ``--rgbd``. Images of any size are scaled to the net's focal length;
intrinsics come from ``--intrinsics FILE`` (3×3, or ``fx fy cx cy``), else the map's camera scaled to
the image. MAP is an SCR run folder or checkpoint, or a pipeline folder (its finetuned net).
In Python: ``Localizer.load(MAP).localize(rgb, depth=None, K=None)`` → :class:`PoseEstimate`.

Errors (DESIGN.md): rotation error = angle of ``R_est R_gtᵀ``; translation error = distance of
camera centres (:func:`fastunc.geometry.pose_errors`).

``fastunc localize`` writes to ``--out``::

    poses.txt          estimated camera-to-world poses of the localized queries (poses.txt format)
    queries.json/.tsv  one record per query: name, ok, c2w, confidence, sigma_t_m, sigma_r_deg,
                       t68_m, t95_m, r68_deg, r95_deg, inliers, correspondences, ms, cov (+ errors)
    report.md/.json    the summary; with ground truth: median/mean errors, accuracy at 2/5/10 cm·°,
                       coordinate L1, failure-detection AUROC, precision at 25/50/75/100 % coverage,
                       the share of errors inside the 68 / 95 % bounds, per confidence lever
    errors.tsv         (ground truth) per query: errors, inliers, correspondences, times
    cdf.png, trajectory.png, reliability.png (+ .pdf)   (ground truth) error CDFs, camera centres,
                       confidence reliability and bound coverage (fastunc.plots)
"""

from __future__ import annotations

import argparse
import glob
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .geometry import backproject, check_intrinsics, invert_pose, pose_errors
from .io import atomic_write_json, atomic_write_text, read_json
from .plots import plot_cdf, plot_reliability, plot_trajectory
from .pose_calibration import (BOUNDS, LEVERS, MEASURES, PoseCalibration, bound_coverage, fit_calibration, raw_measures,
                               successes, uncalibrated, uncertainty_report)
from .pose_solvers import (MODES, SOLVERS, kabsch_covariance, pnp_covariance, ransac_kabsch, ransac_pnp,
                           select_correspondences)
from .poses import pose_distances, read_matrix, read_pose_matrix, write_poses
from .progress import progress_bar
from .scene import evenly_spaced, load_scene, load_spaced, read_depth, read_rgb, scene_poses, split_names
from .scr_data import STRIDE, extra_source, load_frames
from .scr_predict import load_checkpoint, predict_frame
from .threads import torch_threads

__all__ = ["LocalizeConfig", "Localizer", "PoseEstimate", "resolve_map", "expand_queries", "query_frames",
           "calibration_queries", "calibration_subset", "CALIB_SOURCES",
           "summarize_errors", "localize_frames", "learning_curve_point", "run_localize", "register_cli"]

log = logging.getLogger(__name__)

#: Accuracy thresholds reported: (cm, degrees).
THRESHOLDS = ((2.0, 2.0), (5.0, 5.0), (10.0, 10.0))
#: Image files taken as queries in a folder or a glob (depth images ``*.depth.*`` are not queries).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


@dataclass
class LocalizeConfig:
    """``fastunc localize``."""

    run: str  # SCR run folder or checkpoint, or a pipeline folder (its finetuned net)
    scene: str = ""  # scene folder whose `split` frames are the queries (or give `queries`)
    queries: list[str] = field(default_factory=list)  # images, folders of images, globs or scene folders
    out: str = ""  # output folder ("" = RUN/localize-SPLIT-MODE or RUN/localize-queries, "-rgbd" for kabsch)
    split: str = "test"  # queries of a scene
    every: int = 1  # every K-th query frame of a scene
    intrinsics: str = ""  # image queries' K: a file with 3x3 or "fx fy cx cy" ("" = the map's camera, scaled)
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
    sigma_px: float = 1.0  # noise floor of a correspondence (px of the net's input) in the PnP covariance
    sigma_m: float = 0.01  # noise floor of a 3-D pair (m) in the Kabsch covariance
    spread_runs: int = 0  # RANSAC re-runs with other seeds; their distance is the "spread" lever (0 = off)
    calibrate: bool = True  # fit (or reuse) the pose calibration on posed images never queried
    calib_lever: str = "combined"  # what the confidence is built from (fastunc.pose_calibration.LEVERS)
    calib_max: int = 200  # calibration queries per source (held-out training frames, unselected views)
    calib_bounds: str = "constant"  # radii scales: "constant" or "regression" on the query's measures
    calib_sources: str = "auto"  # fit on "real" held-out frames, "rendered" unselected views, "all", or "auto"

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
        if self.calib_sources not in CALIB_SOURCES:
            raise ValueError(f"calib_sources: expected one of {CALIB_SOURCES}, got {self.calib_sources!r}")
        if self.calib_bounds not in BOUNDS:
            raise ValueError(f"calib_bounds: expected one of {BOUNDS}, got {self.calib_bounds!r}")
        if self.calib_lever not in LEVERS:
            raise ValueError(f"calib_lever: expected one of {LEVERS}, got {self.calib_lever!r}")
        if self.sigma_px <= 0 or self.sigma_m <= 0 or self.spread_runs < 0 or self.calib_max < 1:
            raise ValueError(f"sigma_px/sigma_m/calib_max must be positive and spread_runs >= 0, got "
                             f"{self.sigma_px}/{self.sigma_m}/{self.calib_max}/{self.spread_runs}")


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
# one query


#: Outputs of a query that :class:`PoseCalibration.apply` fills in.
_BOUNDS = ("sigma_t_m", "sigma_r_deg", "t68_m", "t95_m", "r68_deg", "r95_deg")


@dataclass
class PoseEstimate:
    """One localized query.

    Attributes:
        name: the query's name.
        ok: a pose was found (enough RANSAC inliers); if not, ``c2w`` is None and ``confidence`` 0.
        c2w: [4, 4] camera-to-world (OpenCV axes, metres, the map's world), or None.
        confidence: probability in [0, 1] that the pose is within 5 cm and 5° of the truth.
        sigma_t_m / sigma_r_deg: predicted RMS translation (m) / rotation (°) error.
        t68_m, t95_m / r68_deg, r95_deg: radii that hold 68 / 95 % of translation / rotation errors.
        cov: [6, 6] calibrated covariance of (rotation δ rad, camera centre m), or None.
        inliers / correspondences: RANSAC inliers / correspondences used.
        ms: wall time of the query (image preparation, net, RANSAC, uncertainty).
        calibrated: False when no calibration queries were available (bounds and confidence raw).
    """

    name: str
    ok: bool
    c2w: np.ndarray | None
    confidence: float
    sigma_t_m: float | None
    sigma_r_deg: float | None
    t68_m: float | None
    t95_m: float | None
    r68_deg: float | None
    r95_deg: float | None
    cov: np.ndarray | None
    inliers: int
    correspondences: int
    ms: float
    calibrated: bool

    @classmethod
    def from_record(cls, rec: dict, calibrated: bool) -> "PoseEstimate":
        return cls(name=rec["name"], ok=rec["ok"], c2w=rec["c2w_est"] if rec["ok"] else None,
                   confidence=rec["confidence"], **{k: rec[k] for k in _BOUNDS},
                   cov=np.array(rec["cov"]) if rec.get("cov") is not None else None, inliers=rec["n_inliers"],
                   correspondences=rec["n_corr"], ms=1e3 * rec["total_s"], calibrated=calibrated)


def _query_json(rec: dict) -> dict:
    """A query's ``queries.json`` record (module docstring)."""
    d = {"name": rec["name"], "ok": bool(rec["ok"]), "c2w": rec["c2w_est"].tolist() if rec["ok"] else None,
         "confidence": rec["confidence"], **{k: rec[k] for k in _BOUNDS},
         "inliers": rec["n_inliers"], "correspondences": rec["n_corr"], "ms": 1e3 * rec["total_s"],
         "cov": rec.get("cov")}
    if rec["c2w_gt"] is not None:
        d.update({"t_err_m": rec["t_err_m"] if rec["ok"] else None, "r_err_deg": rec["r_err_deg"] if rec["ok"] else None})
    return d


def resolve_map(run: str | Path) -> Path:
    """The SCR run (folder or checkpoint) a MAP names: a pipeline folder means its finetuned net
    (``RUN/finetune``, else ``RUN/scr``)."""
    p = Path(run)
    if p.is_dir() and not (p / "checkpoint.pt").is_file():
        for sub in ("finetune", "scr"):
            if (p / sub / "checkpoint.pt").is_file():
                return p / sub
        raise FileNotFoundError(f"{p}: neither an SCR run (checkpoint.pt) nor a pipeline folder (finetune/, scr/)")
    return p


def read_intrinsics(path: str | Path) -> np.ndarray:
    """[3, 3] K from a file holding a 3×3 matrix or one line ``fx fy cx cy`` (errors name the file)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"--intrinsics: file not found: {p}")
    rows = [r.split("#", 1)[0].split() for r in p.read_text().splitlines()]
    rows = [r for r in rows if r]
    if len(rows) == 1 and len(rows[0]) == 4:
        try:
            fx, fy, cx, cy = (float(x) for x in rows[0])
        except ValueError:
            raise ValueError(f"{p}:1: expected 'fx fy cx cy', got {' '.join(rows[0])!r}") from None
        return check_intrinsics([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], what=str(p))
    return check_intrinsics(read_matrix(p, (3, 3), what="intrinsics"), what=str(p))


class Localizer:
    """A loaded map (E-SCRNet and its pose calibration): ``localize`` an image, cheaply, many times.

    ``Localizer.load(MAP)`` reads the net once (MAP: an SCR run folder or checkpoint, or a pipeline
    folder) and fits or reuses its pose calibration; :meth:`localize` takes an image of any size.
    """

    def __init__(self, net, ckpt: dict, cfg: LocalizeConfig, *, net_dir: Path | None = None):
        self.net, self.ckpt, self.cfg = net, ckpt, cfg
        self.net_dir = net_dir
        self.calibration: PoseCalibration = uncalibrated()
        self.calibration_records: list[dict] = []
        self._camera: tuple[np.ndarray, tuple[int, int]] | None = None
        self._train_poses: np.ndarray | None = None

    @classmethod
    def load(cls, run: str | Path, *, rgbd: bool = False, calibrate: bool = True, **settings) -> "Localizer":
        """Load MAP ``run``; ``rgbd`` queries come with depth (Kabsch); ``settings``: LocalizeConfig fields."""
        return cls.from_config(LocalizeConfig(run=str(run), solver="kabsch" if rgbd else "pnp",
                                              calibrate=calibrate, **settings))

    @classmethod
    def from_config(cls, cfg: LocalizeConfig) -> "Localizer":
        torch_threads(cfg.threads)
        net_dir = resolve_map(cfg.run)
        net, ckpt = load_checkpoint(net_dir)
        if cfg.mode != "all" and not net.evidential:
            raise ValueError(f"{cfg.run}: mode {cfg.mode!r} needs the evidential head; this is an L1 SCRNet (use --mode all)")
        loc = cls(net, ckpt, cfg, net_dir=net_dir if net_dir.is_dir() else net_dir.parent)
        if cfg.calibrate:
            loc._calibrate()
        return loc

    # -- the map's camera and the images' preparation

    @property
    def camera(self) -> tuple[np.ndarray, tuple[int, int]]:
        """``(K [3, 3], (H, W))`` of the images the net trained on (its input resolution)."""
        if self._camera is None:
            tc = self.ckpt["train_config"]
            try:
                fr = load_spaced(tc["scene"], tc["split"], 1, downscale=int(tc["downscale"]))[0]
            except (FileNotFoundError, ValueError) as e:
                raise ValueError(f"the map's camera is unknown (its training scene: {e}); give the query's K "
                                 f"(--intrinsics)") from None
            self._camera = (fr.K.copy(), fr.hw)
        return self._camera

    @property
    def train_poses(self) -> np.ndarray:
        """[N, 4, 4] camera-to-world poses of the images the net trained on (its real frames and the rendered
        views of its ``--extra`` sources); [0, 4, 4] if its training scene cannot be read."""
        if self._train_poses is None:
            tc = self.ckpt["train_config"]
            poses = []
            try:
                names = split_names(tc["scene"], tc["split"])[::int(tc["every"])]
                poses.append(scene_poses(tc["scene"], names))
                for entry in tc.get("extra") or []:
                    root, views = extra_source(entry)
                    poses.append(scene_poses(root, views if views is not None else split_names(root, "all")))
            except (FileNotFoundError, ValueError) as e:
                log.warning("the map's training cameras are unknown (%s): no novelty measure", e)
            self._train_poses = np.concatenate(poses) if poses else np.zeros((0, 4, 4))
        return self._train_poses

    def novelty(self, c2w: np.ndarray) -> float:
        """How far a pose is from every camera the net trained on: min over them of centre distance (m) plus the
        optical axes' angle / 100 (10° weigh as 10 cm; :func:`fastunc.poses.nearest_poses`); NaN if unknown."""
        if not len(self.train_poses):
            return math.nan
        dist, ang = pose_distances(self.train_poses, c2w)
        return float(np.min(dist + ang / 100.0))

    def prepare(self, rgb, depth=None, K=None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Scale a query to the net's focal length: ``(rgb [h, w, 3] uint8, K [3, 3], depth [h, w] m or None)``.

        Args:
            rgb: [H, W, 3] uint8 array or an image path.
            depth: [H, W] float z-depth (m, 0 = invalid), a uint16-mm PNG path, or None.
            K: [3, 3] intrinsics of ``rgb``; None = the map's camera scaled to the image's width (the
                aspect must match).
        """
        where = str(rgb) if isinstance(rgb, (str, Path)) else "query image"
        img = read_rgb(rgb) if isinstance(rgb, (str, Path)) else np.asarray(rgb)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"{where}: expected an [H, W, 3] uint8 RGB image, got {img.dtype} {img.shape}")
        H, W = img.shape[:2]
        K_net, (Hn, Wn) = self.camera
        if K is None:
            if abs(H / W - Hn / Wn) > 0.02 * Hn / Wn:
                raise ValueError(f"{where}: {W}x{H} has another aspect than the map's camera ({Wn}x{Hn}); "
                                 f"give its intrinsics (--intrinsics / K=)")
            K = K_net.copy()
            K[0] *= W / Wn
            K[1] *= H / Hn
        K = check_intrinsics(K, what=f"{where}: intrinsics")
        if not (0 < K[0, 2] < W and 0 < K[1, 2] < H):
            raise ValueError(f"{where}: intrinsics (cx, cy) = ({K[0, 2]:g}, {K[1, 2]:g}) lie outside the {W}x{H} "
                             f"image: are they for another image size?")
        d = None
        if depth is not None:
            d = read_depth(depth, 1e-3) if isinstance(depth, (str, Path)) else np.asarray(depth, np.float32)
            if d.shape != (H, W):
                raise ValueError(f"{where}: depth is {d.shape[1]}x{d.shape[0]}, the colour image {W}x{H}")
        s = K_net[0, 0] / K[0, 0]
        w, h = max(STRIDE, int(round(W * s))), max(STRIDE, int(round(H * s)))
        if (w, h) != (W, H):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
            K = K.copy()
            K[0] *= w / W
            K[1] *= h / H
            if d is not None:
                d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)
        return np.ascontiguousarray(img), K, d

    # -- localization

    def localize(self, rgb, depth=None, K=None, *, name: str = "query") -> PoseEstimate:
        """Localize one image (any size; see :meth:`prepare`); ``depth`` is used with ``rgbd`` maps."""
        t0 = time.perf_counter()
        if self.cfg.solver == "kabsch" and depth is None:
            raise ValueError(f"{name}: this localizer takes RGB-D queries (rgbd=True): give depth")
        img, Kq, d = self.prepare(rgb, depth, K)
        rec = self.record(img, Kq, d, name=name)
        rec["total_s"] = time.perf_counter() - t0
        return PoseEstimate.from_record(rec, self.calibration.calibrated)

    def record(self, rgb: np.ndarray, K: np.ndarray, depth: np.ndarray | None = None, c2w_gt=None, *,
               name: str = "query", uncertainty: bool = True) -> dict:
        """Localize an image already at the net's scale (``rgb`` [H, W, 3] uint8, ``K`` its intrinsics):
        the record the reports are made of (pose, counts, timings, raw measures, confidence, bounds and,
        with ``c2w_gt``, errors; ``coord_l1_m`` with ``depth`` and ``c2w_gt``). ``uncertainty=False``
        skips the covariance and calibration (learning-curve points)."""
        cfg = self.cfg
        t0 = time.perf_counter()
        pred = predict_frame(self.net, rgb, self.ckpt["center"])
        t_net = time.perf_counter() - t0
        h, w = pred["coords"].shape[:2]
        coords_N3 = pred["coords"].reshape(-1, 3)
        pix_N2 = pred["pixels"].reshape(-1, 2)
        evid = "epistemic" in pred
        epi_N = pred["epistemic"].mean(-1).ravel() if evid else None
        sel = select_correspondences(epi_N, cfg.keep, cfg.mode)
        cam_cells = None
        if depth is not None:  # the query's depth at the cell centres (pixel 8i + 4 has centre 8i + 4.5)
            cam_cells = backproject(depth, K)[STRIDE // 2::STRIDE, STRIDE // 2::STRIDE][:h, :w].reshape(-1, 3)
        if cfg.solver == "kabsch":
            if cam_cells is None:
                raise ValueError(f"{name}: solver kabsch needs the query's depth")
            cam_N3 = cam_cells[sel]
            n_corr = int(np.isfinite(cam_N3).all(1).sum())  # cells with valid query depth
            solve = lambda seed: ransac_kabsch(cam_N3, coords_N3[sel], inlier_m=cfg.inlier_m,  # noqa: E731
                                               iterations=cfg.iterations, confidence=cfg.confidence,
                                               min_inliers=cfg.min_inliers, seed=seed)
        else:
            n_corr = int(len(coords_N3[sel]))
            solve = lambda seed: ransac_pnp(pix_N2[sel], coords_N3[sel], K, reproj_px=cfg.reproj_px,  # noqa: E731
                                            iterations=cfg.iterations, confidence=cfg.confidence,
                                            min_inliers=cfg.min_inliers, seed=seed)
        res = solve(cfg.seed)
        t1 = time.perf_counter()
        rec = {"name": name, "ok": res.ok, "n_corr": n_corr, "n_inliers": int(res.inliers.sum()),
               "c2w_est": res.c2w, "c2w_gt": None if c2w_gt is None else np.asarray(c2w_gt, np.float64),
               **{k: math.nan for k in MEASURES if k not in ("n_inliers", "n_corr")}}
        cov = None
        if uncertainty and res.ok:
            inl = np.flatnonzero(res.inliers)
            world = coords_N3[sel][inl].astype(np.float64)
            ale = pred["aleatoric"].mean(-1).ravel()[sel][inl].astype(np.float64) if evid else np.zeros(len(inl))
            if cfg.solver == "kabsch":
                cov, _ = kabsch_covariance(cam_N3[inl], world, res.c2w, np.sqrt(ale + cfg.sigma_m ** 2))
            else:
                w2c = invert_pose(res.c2w)
                z = np.maximum((world @ w2c[:3, :3].T + w2c[:3, 3])[:, 2], 1e-3)
                sig = np.sqrt(ale * (K[0, 0] / z) ** 2 + cfg.sigma_px ** 2)
                cov, _ = pnp_covariance(pix_N2[sel][inl], world, K, res.c2w, sig)
            rec.update(raw_measures(cov))
            rec["epistemic"] = float(epi_N[sel][inl].mean()) if evid else math.nan
            rec["novelty_m"] = self.novelty(res.c2w)
            if cfg.spread_runs:
                d_t, d_r = [], []
                for j in range(1, cfg.spread_runs + 1):
                    other = solve(cfg.seed + j)
                    r_e, t_e = pose_errors(other.c2w, res.c2w) if other.ok else (180.0, 1e3)
                    d_t.append(float(t_e))
                    d_r.append(float(r_e))
                rec["spread_t_m"], rec["spread_r_deg"] = max(d_t), max(d_r)
        if uncertainty:
            rec.update(self.calibration.apply(rec, cov))
        else:
            rec.update({"confidence": math.nan, "cov": None, **{k: None for k in _BOUNDS}})
        rec["r_err_deg"], rec["t_err_m"], rec["coord_l1_m"] = math.nan, math.nan, math.nan
        if c2w_gt is not None:
            rec["r_err_deg"], rec["t_err_m"] = ((float(x) for x in pose_errors(res.c2w, c2w_gt)) if res.ok
                                                else (math.inf, math.inf))
            if depth is not None:
                gt_cells = backproject(depth, K, c2w_gt)[STRIDE // 2::STRIDE, STRIDE // 2::STRIDE][:h, :w]
                valid = np.isfinite(gt_cells).all(-1)
                if valid.any():
                    rec["coord_l1_m"] = float(np.abs(pred["coords"] - gt_cells)[valid].sum(-1).mean())
        t2 = time.perf_counter()
        rec.update({"net_s": t_net, "ransac_s": res.seconds, "unc_s": t2 - t1, "total_s": t2 - t0})
        return rec

    def frame_record(self, fr, *, uncertainty: bool = True) -> dict:
        """:meth:`record` of a scene frame loaded at the net's downscale (its depth is used by Kabsch and
        for the coordinate error; its pose is the ground truth)."""
        return self.record(fr.rgb, fr.K, fr.depth, fr.c2w, name=fr.name, uncertainty=uncertainty)

    # -- calibration

    def _calib_settings(self) -> dict:
        """What the calibration queries' records depend on (the cache's key); the lever, the bounds model and the
        sources are fitted from the records on every load (cheap)."""
        c = self.cfg
        return {k: getattr(c, k) for k in ("keep", "mode", "solver", "reproj_px", "inlier_m", "iterations", "confidence",
                                           "min_inliers", "seed", "sigma_px", "sigma_m", "spread_runs", "calib_max")}

    def _calibrate(self) -> None:
        """Localize the :func:`calibration_queries` (or reuse their records from ``NET/calibration-SOLVER.json``,
        written for the same checkpoint step and settings) and fit the pose calibration on those of
        ``cfg.calib_sources`` (:func:`calibration_subset`)."""
        path = self.net_dir / f"calibration-{self.cfg.solver}.json"
        key = {"step": int(self.ckpt["step"]), "settings": self._calib_settings()}
        recs = None
        if path.is_file():
            try:
                d = read_json(path)
                if d.get("key") == key:
                    recs = d["records"]
                    self._camera = (np.array(d["camera"]["K"]), tuple(d["camera"]["hw"]))
                    self._train_poses = np.array(d["train_poses"]).reshape(-1, 4, 4)
            except (ValueError, KeyError, TypeError) as e:
                log.warning("%s: not reused (%s); localizing the calibration queries again", path, e)
        if recs is None:
            recs = self._calibration_records()
            K, hw = self.camera
            try:
                atomic_write_json(path, {"key": key, "records": recs, "camera": {"K": K.tolist(), "hw": list(hw)},
                                         "train_poses": self.train_poses.tolist()})
            except OSError as e:  # a read-only map still localizes; it localizes them again next time
                log.warning("pose calibration not cached (%s)", e)
        self.calibration_records = recs
        fit_on = calibration_subset(recs, self.cfg.calib_sources)
        sources = {src: [r["name"] for r in fit_on if r["source"] == src] for src in ("real", "rendered")}
        self.calibration = fit_calibration(fit_on, self.cfg.calib_lever, {k: v for k, v in sources.items() if v},
                                           bounds=self.cfg.calib_bounds)
        log.info("pose calibration: %d queries (%d failures), scales t68 %.2f t95 %.2f r68 %.2f r95 %.2f", len(fit_on),
                 self.calibration.n_failures, *(self.calibration.scales[k] for k in ("t68", "t95", "r68", "r95")))

    def _calibration_records(self) -> list[dict]:
        frames, _ = calibration_queries(self.net_dir, self.ckpt, self.cfg.calib_max)
        self.calibration = uncalibrated()  # the records' raw measures do not depend on it
        recs = []
        rgbd = self.cfg.solver == "kabsch"
        for src, fr in progress_bar(frames, desc="pose calibration", unit="query"):
            if src == "real":
                rec = self.frame_record(fr)
            else:
                img, K, d = self.prepare(fr.rgb, fr.depth if rgbd else None, fr.K)
                rec = self.record(img, K, d, fr.c2w, name=fr.name)
            recs.append({"source": src, **{k: v for k, v in rec.items() if k in _CAL_KEYS}})
        return recs


#: Which calibration queries the calibration is fitted on (:func:`calibration_subset`).
CALIB_SOURCES = ("auto", "all", "real", "rendered")
#: ``auto`` takes the rendered views alone from this many on.
MIN_RENDERED = 20


def calibration_subset(records: list[dict], sources: str) -> list[dict]:
    """The calibration records to fit on: ``all``, only ``real`` (held-out training frames) or only ``rendered``
    (unselected views); ``auto``: the rendered views when there are at least :data:`MIN_RENDERED`, else all —
    rendered views sit at novel poses like the queries, held-out training frames between training cameras
    (docs/RESULTS.md, "How far to trust a pose")."""
    if sources not in CALIB_SOURCES:
        raise ValueError(f"calib_sources: expected one of {CALIB_SOURCES}, got {sources!r}")
    rendered = [r for r in records if r["source"] == "rendered"]
    if sources == "auto":
        return rendered if len(rendered) >= MIN_RENDERED else records
    return records if sources == "all" else [r for r in records if r["source"] == sources]


#: What a calibration record keeps (the cache's ``records``).
_CAL_KEYS = ("name", "ok", "t_err_m", "r_err_deg", *MEASURES)


def calibration_queries(net_dir: Path, ckpt: dict, max_per_source: int) -> tuple[list, dict]:
    """Posed images the net did not train on and that are no test query: ``([(source, Frame)], sources)``.

    * ``real``: frames of the training split that the few-view setting (``every``) left out, at the
      net's downscale (at most ``max_per_source``, evenly spaced);
    * ``rendered``: views of the render folder beside the run (``NET/../render``, the pipeline's layout)
      that the net's ``--extra`` sources did not include — for a finetuned net, the views selection did
      not pick (at most ``max_per_source``).
    """
    tc = ckpt["train_config"]
    out, sources = [], {}
    try:
        names = split_names(tc["scene"], tc["split"])
        used = set(names[::int(tc["every"])])
        held = [n for n in names if n not in used]
        if held:
            held = [held[i] for i in evenly_spaced(len(held), max_per_source)]
            frames = load_scene(tc["scene"], downscale=int(tc["downscale"]), names=held).frames
            out += [("real", f) for f in frames]
            sources["real"] = [f.name for f in frames]
    except (FileNotFoundError, ValueError) as e:
        log.warning("pose calibration: no held-out training frames (%s)", e)
    render = net_dir.parent / "render"
    if (render / "summary.json").is_file():
        trained: set[str] = set()
        everything = False
        for entry in tc.get("extra") or []:
            root, views = extra_source(entry)
            if root.resolve() == render.resolve():
                everything |= views is None
                trained |= set(views or [])
        if not everything:
            views = [n for n in split_names(render, "all") if n not in trained]
            if views:
                views = [views[i] for i in evenly_spaced(len(views), max_per_source)]
                frames = load_scene(render, names=views).frames
                out += [("rendered", f) for f in frames]
                sources["rendered"] = [f.name for f in frames]
    if not out:
        log.warning("pose calibration: no calibration queries (every = 1 and no unselected rendered views): "
                    "confidence and bounds are uncalibrated")
    return out, sources


# ----------------------------------------------------------------------------------------------
# queries


def expand_queries(entries: list[str]) -> list[tuple[str, Path]]:
    """``[("scene" | "image", path)]`` of the QUERY arguments: images, folders (a scene layout, else the
    images in it), globs. FileNotFoundError / ValueError name the argument."""
    from .scene import detect_layout

    def is_image(p: Path) -> bool:
        return p.suffix.lower() in IMAGE_SUFFIXES and ".depth." not in p.name

    out = []
    for e in entries:
        if any(ch in e for ch in "*?["):
            hits = [Path(h) for h in sorted(glob.glob(e)) if is_image(Path(h))]
            if not hits:
                raise FileNotFoundError(f"query {e!r}: no image matches")
            out += [("image", h) for h in hits]
            continue
        p = Path(e)
        if p.is_dir():
            try:
                detect_layout(p)
                out.append(("scene", p))
                continue
            except FileNotFoundError:
                pass
            hits = sorted(q for q in p.iterdir() if q.is_file() and is_image(q))
            if not hits:
                raise FileNotFoundError(f"query folder {p}: no images ({', '.join(IMAGE_SUFFIXES)}) and not a scene")
            out += [("image", h) for h in hits]
        elif p.is_file():
            if not is_image(p):
                raise ValueError(f"query {p}: not an image (expected {', '.join(IMAGE_SUFFIXES)})")
            out.append(("image", p))
        else:
            raise FileNotFoundError(f"query not found: {p}")
    return out


def _sidecar(image: Path, suffix: str) -> Path:
    """``NAME.pose.txt`` / ``NAME.depth.png`` beside ``NAME.png`` or ``NAME.color.png``."""
    stem = image.name[: -len(image.suffix)]
    stem = stem[: -len(".color")] if stem.endswith(".color") else stem
    return image.with_name(stem + suffix)


def query_frames(cfg: LocalizeConfig, ckpt: dict):
    """The query frames of ``cfg.split`` of ``cfg.scene`` at the downscale the checkpoint's net was trained at
    (the resolution its scene coordinates and intrinsics refer to)."""
    return load_frames(cfg.scene, cfg.split, cfg.every, int(ckpt["train_config"]["downscale"]))


def localize_frames(net, ckpt: dict, frames, cfg: LocalizeConfig, *, progress: bool = True) -> list[dict]:
    """Localize scene frames without pose uncertainty (learning-curve points): one record per frame
    (errors, pose, counts, timings). ``ckpt`` needs only ``center``; ``progress=False`` hides the bar."""
    loc = Localizer(net, ckpt, cfg)
    return [loc.frame_record(fr, uncertainty=False)
            for fr in progress_bar(frames, desc=f"localize ({cfg.mode}, {cfg.solver})", unit="query",
                                   disable=not progress)]


def learning_curve_point(net, center, frames) -> dict:
    """One point of a training's learning curve (:data:`fastunc.scr_train.CurvePoint`): localize
    ``frames`` with ``net`` (in eval mode; confident 60 % for the evidential head, all cells for L1)
    given the scene centre ``center`` [3]: ``median_t_cm``, ``median_r_deg``, ``acc_5cm_5deg`` (%)
    and ``coord_l1_m`` (mean L1 of the predicted scene coordinates over valid cells)."""
    import torch

    lc = LocalizeConfig(run="", scene="", mode="confident" if net.evidential else "all", plots=False)
    with torch.no_grad():
        recs = localize_frames(net, {"center": center}, frames, lc, progress=False)
    s = summarize_errors(np.array([r["t_err_m"] for r in recs]), np.array([r["r_err_deg"] for r in recs]))
    return {"median_t_cm": s["median_t_cm"], "median_r_deg": s["median_r_deg"], "acc_5cm_5deg": s["acc_5cm_5deg"],
            "coord_l1_m": float(np.nanmean([r["coord_l1_m"] for r in recs]))}


def _image_records(loc: Localizer, images: list[Path], cfg: LocalizeConfig) -> list[dict]:
    K = read_intrinsics(cfg.intrinsics) if cfg.intrinsics else None
    rgbd = cfg.solver == "kabsch"
    recs = []
    for p in progress_bar(images, desc=f"localize ({cfg.mode}, {cfg.solver})", unit="query"):
        t0 = time.perf_counter()
        dpath = _sidecar(p, ".depth.png")
        if rgbd and not dpath.is_file():
            raise FileNotFoundError(f"{p}: --rgbd needs its depth image {dpath.name} beside it")
        ppath = _sidecar(p, ".pose.txt")
        gt = read_pose_matrix(ppath) if ppath.is_file() else None
        img, Kq, d = loc.prepare(p, dpath if dpath.is_file() else None, K)
        name = _sidecar(p, "").name
        rec = loc.record(img, Kq, d, gt, name=name)
        rec["total_s"] = time.perf_counter() - t0
        recs.append(rec)
    return recs


# ----------------------------------------------------------------------------------------------
# the stage


def run_localize(cfg: LocalizeConfig, *, frames=None) -> dict:
    """Localize the queries (``cfg.queries``, else ``cfg.split`` of ``cfg.scene``); writes the outputs of the
    module docstring, all at the end (a failed query file leaves none).

    Args:
        cfg: the stage config.
        frames: already loaded query frames (at the checkpoint's downscale) to reuse across runs.

    Returns:
        the report dict (also ``report.json``); ``report["curves"]`` (not in the file) holds the error
        arrays ``(t_err_m, r_err_deg)`` for plots (empty without ground truth).
    """
    entries = expand_queries(cfg.queries) if cfg.queries else []
    if not entries and frames is None and not cfg.scene:
        raise ValueError("localize: no queries (give a scene folder or images)")
    loc = Localizer.from_config(cfg)
    recs = []
    if frames is not None or not entries:
        frames = frames if frames is not None else query_frames(cfg, loc.ckpt)
        recs += [loc.frame_record(fr)
                 for fr in progress_bar(frames, desc=f"localize ({cfg.mode}, {cfg.solver})", unit="query")]
    for kind, path in _grouped(entries):
        if kind == "scene":
            sub = LocalizeConfig(**{**asdict(cfg), "scene": str(path), "queries": []})
            recs += [loc.frame_record(fr) for fr in progress_bar(query_frames(sub, loc.ckpt), desc="localize", unit="query")]
        else:
            recs += _image_records(loc, path, cfg)
    _unique_names(recs)
    calib_names = {n for v in loc.calibration.sources.values() for n in v}
    overlap = sorted(calib_names & {r["name"] for r in recs}) if not entries or any(k == "scene" for k, _ in entries) \
        else []
    rgbd = "-rgbd" if cfg.solver == "kabsch" else ""
    default = f"localize-{cfg.split}-{cfg.mode}{rgbd}" if not entries else f"localize-queries{rgbd}"
    out = Path(cfg.out) if cfg.out else loc.net_dir / default
    report = _write_outputs(out, cfg, loc, recs, overlap)
    s = report["summary"]
    if "median_t_cm" in s:
        log.info("localize %s (%s): median %.1f cm / %.2f°, %.1f %% under 5 cm/5°, RANSAC %.1f ms → %s", cfg.mode,
                 cfg.solver, s["median_t_cm"], s["median_r_deg"], s["acc_5cm_5deg"], s["ransac_ms_mean"], out)
    return report


def _grouped(entries):
    """Consecutive image entries as one list (one progress bar), scenes one by one."""
    group: list[Path] = []
    for kind, p in entries:
        if kind == "image":
            group.append(p)
            continue
        if group:
            yield "image", group
            group = []
        yield kind, p
    if group:
        yield "image", group


def _unique_names(recs: list[dict]) -> None:
    seen: dict[str, int] = {}
    for r in recs:
        n = seen.get(r["name"], 0)
        seen[r["name"]] = n + 1
        if n:
            r["name"] = f"{r['name']}-{n + 1}"


def _write_outputs(out: Path, cfg: LocalizeConfig, loc: Localizer, recs: list[dict], overlap: list[str]) -> dict:
    gt = [r for r in recs if r["c2w_gt"] is not None]
    ok = [r for r in recs if r["ok"]]
    summary = {"n_queries": len(recs), "n_localized": len(ok), "n_with_ground_truth": len(gt),
               "mean_confidence": float(np.mean([r["confidence"] for r in recs])) if recs else math.nan,
               "net_ms_mean": 1e3 * float(np.mean([r["net_s"] for r in recs])) if recs else math.nan,
               "ransac_ms_mean": 1e3 * float(np.mean([r["ransac_s"] for r in recs])) if recs else math.nan,
               "ransac_ms_median": 1e3 * float(np.median([r["ransac_s"] for r in recs])) if recs else math.nan,
               "uncertainty_ms_mean": 1e3 * float(np.mean([r["unc_s"] for r in recs])) if recs else math.nan,
               "query_ms_mean": 1e3 * float(np.mean([r["total_s"] for r in recs])) if recs else math.nan,
               "mean_correspondences": float(np.mean([r["n_corr"] for r in recs])) if recs else math.nan,
               "mean_inliers": float(np.mean([r["n_inliers"] for r in recs])) if recs else math.nan}
    t_err = np.array([r["t_err_m"] for r in gt])
    r_err = np.array([r["r_err_deg"] for r in gt])
    unc = None
    if gt:
        summary.update(summarize_errors(t_err, r_err))
        summary["n_queries"] = len(recs)
        summary["mean_coord_l1_m"] = float(np.nanmean([r["coord_l1_m"] for r in gt])) \
            if np.isfinite([r["coord_l1_m"] for r in gt]).any() else math.nan
        cfg_sources = calibration_subset(loc.calibration_records, cfg.calib_sources)
        unc = uncertainty_report(gt, loc.calibration, cfg_sources)
        if unc is not None and loc.calibration.calibrated:  # the same fit on each source of calibration queries
            unc["bounds_by_source"] = {}
            for src in ("real", "rendered", "all"):
                sub = calibration_subset(loc.calibration_records, src)
                if sum(r["ok"] for r in sub) >= 2:
                    cl = fit_calibration(sub, loc.calibration.lever, bounds=loc.calibration.bounds, quiet=True)
                    unc["bounds_by_source"][src] = {**bound_coverage(gt, cl), "n_calibration": len(sub),
                                                    "auroc": uncertainty_report(
                                                        [{**r, "confidence": cl.confidence(r)} for r in gt], cl, sub)["auroc"]}
    cal = loc.calibration
    report = {"config": asdict(cfg), "solver": cfg.solver, "checkpoint_step": int(loc.ckpt["step"]),
              "loss": loc.ckpt["train_config"]["loss"], "summary": summary, "uncertainty": unc,
              "calibration": {"calibrated": cal.calibrated, "lever": cal.lever, "n_queries": cal.n_queries,
                              "n_failures": cal.n_failures, "scales": cal.scales,
                              "sources": {k: len(v) for k, v in cal.sources.items()},
                              "queries_also_calibration": overlap},
              "frames": [{k: v for k, v in r.items() if not k.startswith("c2w") and k != "cov"} for r in recs]}
    if overlap:
        log.warning("%d queries were also calibration queries (e.g. %s): the uncertainty report is optimistic",
                    len(overlap), overlap[0])
    out.mkdir(parents=True, exist_ok=True)
    if ok:
        write_poses(out / "poses.txt", np.stack([r["c2w_est"] for r in ok]), names=[r["name"] for r in ok])
    else:
        (out / "poses.txt").unlink(missing_ok=True)
    qs = [_query_json(r) for r in recs]
    atomic_write_json(out / "queries.json", qs)
    cols = ["name", "ok", "confidence", *_BOUNDS, "inliers", "correspondences", "ms"]
    fmt = lambda v: "" if v is None else (f"{v:.6g}" if isinstance(v, float) else str(int(v) if isinstance(v, bool) else v))  # noqa: E731
    rows = ["\t".join(cols + ["c2w (row-major 4x4)"])]
    rows += ["\t".join([fmt(q[c]) for c in cols] + [" ".join(f"{x:.9g}" for x in np.ravel(q["c2w"])) if q["c2w"] else ""])
             for q in qs]
    atomic_write_text(out / "queries.tsv", "\n".join(rows) + "\n")
    if gt:
        rows = ["name\tok\tt_err_cm\tr_err_deg\tn_corr\tn_inliers\tcoord_l1_m\tnet_ms\transac_ms\tconfidence"]
        rows += [f"{r['name']}\t{int(r['ok'])}\t{100 * r['t_err_m']:.3f}\t{r['r_err_deg']:.4f}\t{r['n_corr']}\t"
                 f"{r['n_inliers']}\t{r['coord_l1_m']:.4f}\t{1e3 * r['net_s']:.1f}\t{1e3 * r['ransac_s']:.1f}\t"
                 f"{r['confidence']:.4f}" for r in gt]
        atomic_write_text(out / "errors.tsv", "\n".join(rows) + "\n")
    atomic_write_json(out / "report.json", report)
    atomic_write_text(out / "report.md", _report_md(cfg, report))
    if cfg.plots and gt:
        plot_cdf(out / "cdf.png", {f"{report['loss']}, {cfg.mode}": (t_err, r_err)})
        plot_trajectory(out / "trajectory.png", np.stack([r["c2w_gt"] for r in gt]),
                        np.stack([r["c2w_est"] for r in gt]), np.array([r["ok"] for r in gt]))
        plot_reliability(out / "reliability.png", np.array([r["confidence"] for r in gt]), successes(gt),
                         unc["bounds"] if unc else {})
    report["curves"] = (t_err, r_err)
    return report


def _report_md(cfg: LocalizeConfig, report: dict) -> str:
    s, u, c = report["summary"], report["uncertainty"], report["calibration"]
    what = f"split `{cfg.split}` of `{Path(cfg.scene).name}`" if cfg.scene and not cfg.queries else \
        f"{s['n_queries']} query images"
    lines = [
        f"# Localization report: {what}",
        "",
        f"- map: `{cfg.run}` ({report['loss']} loss, step {report['checkpoint_step']})",
        f"- mode: **{cfg.mode}**" + (f" (keep {cfg.keep:.0%})" if cfg.mode != "all" else ""),
        (f"- RANSAC (solver `kabsch`, RGB-D query): 3-point rigid fits + Kabsch refinement, threshold "
         f"{100 * cfg.inlier_m:g} cm, ≤ {cfg.iterations} iterations" if cfg.solver == "kabsch" else
         f"- RANSAC (solver `pnp`, RGB query): AP3P + LM refinement, threshold {cfg.reproj_px:g} px, "
         f"≤ {cfg.iterations} iterations"),
        f"- queries: {s['n_queries']} ({s['n_queries'] - s['n_localized']} not localized, "
        f"{s['n_with_ground_truth']} with ground truth)",
        (f"- pose calibration: lever `{c['lever']}`, {c['n_queries']} calibration queries "
         f"({', '.join(f'{n} {k}' for k, n in c['sources'].items())}; {c['n_failures']} failures), never the queries"
         if c["calibrated"] else "- pose calibration: **none** (no calibration queries): confidence and bounds are raw"),
        "",
        "| metric | value |",
        "| --- | --- |",
    ]
    if "median_t_cm" in s:
        lines += [f"| median translation / rotation error | {s['median_t_cm']:.2f} cm, {s['median_r_deg']:.2f}° |",
                  f"| mean translation / rotation error | {s['mean_t_cm']:.2f} cm, {s['mean_r_deg']:.2f}° |"]
        lines += [f"| queries under {tc:g} cm, {td:g}° | {s[f'acc_{tc:g}cm_{td:g}deg']:.1f} % |" for tc, td in THRESHOLDS]
        lines += [f"| mean scene-coordinate L1 distance | {s['mean_coord_l1_m']:.3f} m |"]
    lines += [
        f"| mean confidence | {s['mean_confidence']:.3f} |",
        f"| correspondences / inliers per query | {s['mean_correspondences']:.0f} / {s['mean_inliers']:.0f} |",
        f"| RANSAC time per query (mean, median) | {s['ransac_ms_mean']:.1f} ms, {s['ransac_ms_median']:.1f} ms |",
        f"| net forward / uncertainty per query | {s['net_ms_mean']:.1f} ms / {s['uncertainty_ms_mean']:.1f} ms |",
        f"| total time per query | {s['query_ms_mean']:.1f} ms |",
        "",
    ]
    if u:
        b = u["bounds"]
        lines += [
            "## How far to trust the poses",
            "",
            f"Failure = not localized or over 5 cm / 5° ({u['n_failures']} of {u['n_queries']}). Confidence lever "
            f"`{u['lever']}`: failure-detection AUROC **{u['auroc']:.3f}** (inlier count: {u['levers']['inliers']['auroc']:.3f}); "
            f"precision at 25/50/75/100 % coverage " + " / ".join(f"{v:.1f}" for v in u["precision_at"].values()) +
            f" %, area {u['auc']:.1f} %. Errors inside the predicted bounds (localized queries): translation "
            f"{b['t68']:.1f} % in t68, {b['t95']:.1f} % in t95; rotation {b['r68']:.1f} % in r68, {b['r95']:.1f} % in r95.",
            "",
            "| lever | AUROC | precision at 50 % | area | mean confidence of the failures |",
            "| --- | ---: | ---: | ---: | ---: |",
        ]
        lines += [f"| {k} | {v['auroc']:.3f} | {v['precision_at']['50']:.1f} % | {v['auc']:.1f} % | "
                  f"{v['mean_confidence_failures']:.3f} |" for k, v in u["levers"].items()]
        for name, bb in u.get("bounds_by_source", {}).items():
            lines.append(f"\nCalibrated on the {name} calibration queries ({bb['n_calibration']}): AUROC {bb['auroc']:.3f}; "
                         f"{bb['t68']:.1f} / {bb['t95']:.1f} % of translation errors in t68 / t95, {bb['r68']:.1f} / "
                         f"{bb['r95']:.1f} % of rotation errors in r68 / r95.")
        for name, bb in u.get("bounds_by_model", {}).items():
            lines.append(f"\nBounds calibrated `{name}`: {bb['t68']:.1f} / {bb['t95']:.1f} % of translation errors in "
                         f"t68 / t95, {bb['r68']:.1f} / {bb['r95']:.1f} % of rotation errors in r68 / r95.")
        lines += ["", "![reliability](reliability.png)", ""]
    return "\n".join(lines)


def _localize_cmd(args: argparse.Namespace) -> int:
    queries = list(args.queries)
    scene = ""
    if len(queries) == 1 and Path(queries[0]).is_dir() and expand_queries(queries)[0][0] == "scene":
        scene, queries = queries[0], []
    run_localize(LocalizeConfig(run=args.run, scene=scene, queries=queries, out=args.out or "", split=args.split,
                                every=args.every, intrinsics=args.intrinsics or "", keep=args.keep, mode=args.mode,
                                reproj_px=args.reproj_px, solver="kabsch" if args.rgbd else "pnp",
                                inlier_m=args.inlier_m, iterations=args.iterations, seed=args.seed, threads=args.threads,
                                plots=not args.no_plots, spread_runs=args.spread_runs,
                                calibrate=not args.no_calibration, calib_lever=args.lever,
                                calib_bounds=args.bounds, calib_sources=args.calib_sources))
    return 0


def register_cli(subparsers) -> None:
    """``fastunc localize MAP QUERY...``."""
    d = LocalizeConfig(run="")
    p = subparsers.add_parser("localize", help="poses of query images (RANSAC-PnP, or RGB-D Kabsch) with a calibrated "
                                               "confidence and error bounds each")
    p.add_argument("run", metavar="MAP", help="SCR run folder or checkpoint, or a pipeline folder (its finetuned net)")
    p.add_argument("queries", metavar="QUERY", nargs="+",
                   help="a scene folder (its --split frames, ground truth from the scene), or images, folders of "
                        "images, globs (NAME.pose.txt beside an image is its ground truth, NAME.depth.png its depth)")
    p.add_argument("--split", default=d.split, help="split of a scene QUERY (default %(default)s)")
    p.add_argument("--every", type=int, default=d.every, help="every K-th frame of a scene QUERY")
    p.add_argument("--intrinsics", metavar="FILE",
                   help="the images' intrinsics: 3x3, or one line 'fx fy cx cy' (default: the map's camera, scaled)")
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
    p.add_argument("--lever", choices=LEVERS, default=d.calib_lever,
                   help="what the confidence is built from (default %(default)s; docs/RESULTS.md)")
    p.add_argument("--bounds", choices=BOUNDS, default=d.calib_bounds,
                   help="how the error bounds are calibrated: one scale per radius, or scales regressed on the "
                        "query's epistemic uncertainty and inliers (default %(default)s)")
    p.add_argument("--calib-sources", choices=CALIB_SOURCES, default=d.calib_sources,
                   help="calibration queries to fit on: held-out training frames (real), unselected rendered views, "
                        "all, or auto (rendered views when there are 20, else all; default %(default)s)")
    p.add_argument("--spread-runs", type=int, default=d.spread_runs,
                   help="RANSAC re-runs with other seeds for the 'spread' lever (default %(default)s = off)")
    p.add_argument("--no-calibration", action="store_true",
                   help="skip the pose calibration (confidence and bounds from the raw covariance)")
    p.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads (default 0: FASTUNC_THREADS or the cores)")
    p.add_argument("--out", help="output folder (default MAP/localize-SPLIT-MODE or MAP/localize-queries, + -rgbd)")
    p.add_argument("--no-plots", action="store_true")
    p.set_defaults(func=_localize_cmd)
