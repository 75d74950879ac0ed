"""The localizer: load a map once, then the pose of any query image with how far to trust it.

``Localizer.load(MAP)`` reads an E-SCRNet (MAP: an SCR run folder or checkpoint, or a pipeline folder:
its finetuned net) and its pose calibration; :meth:`Localizer.localize` takes an RGB image of any size
(scaled to the net's focal length; intrinsics given, or the map's camera scaled to the image) and,
for an RGB-D map, its depth, and returns a :class:`PoseEstimate`. :mod:`fastunc.localize` is the
``fastunc localize`` command over it (query files, reports).

Per image the net predicts a scene coordinate per output cell (stride 8); each cell centre pixel and
its coordinate form a 2D–3D correspondence. With the evidential head every correspondence has an
epistemic uncertainty ``β / (ν (α − 1))`` (mean over xyz); ``mode`` picks the correspondences
(:func:`fastunc.pose_solvers.select_correspondences`: the paper's most ``confident`` 60 %, ``all``, or
the ``uncertain`` rest) and ``solver`` the pose (:mod:`fastunc.pose_solvers`: RANSAC-PnP on RGB
queries, the paper's; RANSAC-Kabsch against the query's depth for RGB-D maps).

Beyond the paper every pose carries a *confidence* (probability of being within 5 cm / 5°) and
error bounds (σ_t, σ_R, radii holding 68 / 95 % of the errors, a 6×6 covariance): the Gauss–Newton
covariance of the refined pose on its inliers, weighted by the evidential head's aleatoric variance,
calibrated with the other raw measures (inliers, epistemic uncertainty, the pose's distance from the
cameras the net trained on) on posed images the net never trained on and that are not queried —
training frames the few-view setting left out and rendered views selection did not pick
(:func:`calibration_queries`, :mod:`fastunc.pose_calibration`; their records are cached as
``NET/calibration-SOLVER.json``).

Errors (DESIGN.md): rotation error = angle of ``R_est R_gtᵀ``; translation error = distance of
camera centres (:func:`fastunc.geometry.pose_errors`).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .geometry import backproject, check_intrinsics, invert_pose, pose_errors
from .io import atomic_write_json, read_json, remove_stale_temps
from .pose_calibration import BOUNDS, LEVERS, MEASURES, PoseCalibration, fit_calibration, raw_measures, uncalibrated
from .pose_solvers import (MODES, SOLVERS, kabsch_covariance, pnp_covariance, ransac_kabsch, ransac_pnp,
                           select_correspondences)
from .poses import pose_distances, read_matrix
from .progress import progress_bar
from .scene import evenly_spaced, load_scene, load_spaced, read_depth, read_rgb, scene_poses, split_names
from .scr_data import STRIDE, extra_source, heldout_frames
from .scr_predict import load_checkpoint, predict_frame
from .threads import torch_threads

__all__ = ["LocalizeConfig", "Localizer", "PoseEstimate", "ESTIMATE_BOUNDS", "THRESHOLDS", "CALIB_SOURCES",
           "MIN_RENDERED", "resolve_map", "read_intrinsics", "calibration_queries", "calibration_subset",
           "summarize_errors", "localize_frames", "learning_curve_point"]

log = logging.getLogger(__name__)

#: Accuracy thresholds reported: (cm, degrees).
THRESHOLDS = ((2.0, 2.0), (5.0, 5.0), (10.0, 10.0))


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
    # what the confidence is built from (fastunc.pose_calibration.LEVERS); "covariance": the best mean failure-detection
    # AUROC over RedKitchen / the demo, RGB / RGB-D and three nets, and never under 0.54 (docs/RESULTS.md)
    calib_lever: str = "covariance"
    calib_max: int = 200  # calibration queries per source (held-out training frames, unselected views)
    calib_bounds: str = "constant"  # radii scales: "constant", "regression" on the query's measures, or "weighted"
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
ESTIMATE_BOUNDS = ("sigma_t_m", "sigma_r_deg", "t68_m", "t95_m", "r68_deg", "r95_deg")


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
                   confidence=rec["confidence"], **{k: rec[k] for k in ESTIMATE_BOUNDS},
                   cov=np.array(rec["cov"]) if rec.get("cov") is not None else None, inliers=rec["n_inliers"],
                   correspondences=rec["n_corr"], ms=1e3 * rec["total_s"], calibrated=calibrated)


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
            rec.update({"confidence": math.nan, "cov": None, **{k: None for k in ESTIMATE_BOUNDS}})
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
                remove_stale_temps(path.parent, [path.name])  # a load killed while it wrote the cache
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
        frames = calibration_queries(self.net_dir, self.ckpt, self.cfg.calib_max)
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


def calibration_queries(net_dir: Path, ckpt: dict, max_per_source: int) -> list:
    """Posed images the net did not train on and that are no test query: ``[(source, Frame)]``.

    * ``real``: frames of the training split that the few-view setting (``every``) left out, at the
      net's downscale (at most ``max_per_source``, evenly spaced);
    * ``rendered``: views of the render folder beside the run (``NET/../render``, the pipeline's layout)
      that the net's ``--extra`` sources did not include — for a finetuned net, the views selection did
      not pick (at most ``max_per_source``).
    """
    tc = ckpt["train_config"]
    out = []
    try:
        frames = heldout_frames(tc["scene"], tc["split"], int(tc["every"]), max_per_source, int(tc["downscale"]))
        out += [("real", f) for f in frames]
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
    if not out:
        log.warning("pose calibration: no calibration queries (every = 1 and no unselected rendered views): "
                    "confidence and bounds are uncalibrated")
    return out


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
