"""Training and prediction for (E-)SCRNet (paper, Sec. III-B): ``fastunc scr train|predict``.

Targets are scene coordinates back-projected from depth and pose (:func:`fastunc.geometry.backproject`),
sampled at the output cells' pixels (stride 8) and expressed relative to the scene centre (m).
Real frames weigh 1; rendered views (``--extra RENDER_DIR``, the render stage's output, or
``--extra SELECTION.json``, the views ``fastunc select`` chose from one) are
masked where the U-NeRF colour/depth variance is over a threshold and otherwise weighted by
``κ = exp(−2 (σ²_c + σ²_z))``.

Run folder (self-describing)::

    RUN/checkpoint.pt   net weights + net config + train config + scene centre + optimiser + RNG
    RUN/config.json     the train config (human-readable copy)
    RUN/history.jsonl   one line per logged step (step, loss, median coordinate error, lr, time)
    RUN/curve.jsonl     the learning curve: every ``eval_every`` steps the ``eval_split`` frames are
                        localized (step, seconds, median_t_cm, median_r_deg, acc_5cm_5deg, coord_l1_m)
    RUN/curve-median.png, RUN/curve-l1.png (+ .pdf)   its plots

Every file is written atomically (:mod:`fastunc.io`); ``--resume`` continues a run,
``--init CKPT`` finetunes from another run's weights (keeping its scene centre).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from .clock import now
from .evidential import evidential_loss, kappa_from_variance, l1_loss
from .geometry import backproject, color_agreement
from .io import atomic_save_npz, atomic_torch_save, atomic_write_json, atomic_write_png, read_json, read_torch
from .poses import nearest_poses
from .progress import progress_bar
from .scene import downscale_frame, load_scene, load_spaced, scene_bounds
from .scr_net import NetConfig, SCRNet
from .threads import follow_grant, torch_threads

__all__ = [
    "TrainConfig",
    "PredictConfig",
    "SCRDataset",
    "ViewTargets",
    "frame_targets",
    "load_render_views",
    "extra_source",
    "load_frames",
    "load_checkpoint",
    "save_checkpoint",
    "predict_frame",
    "run_train",
    "run_predict",
    "register_cli",
]

log = logging.getLogger(__name__)

CKPT_FORMAT = "fastunc.scr"
CKPT_VERSION = 1
STRIDE = SCRNet.OUTPUT_STRIDE


# ----------------------------------------------------------------------------------------------
# configs


@dataclass
class TrainConfig:
    """``fastunc scr train``: one field per option."""

    scene: str  # scene folder (anything fastunc.scene.load_scene reads)
    out: str = "runs/scr"  # run folder
    split: str = "train"  # split of the scene to train on
    every: int = 4  # use every K-th frame of the split
    downscale: int = 0  # image downscale factor (2: 640×480 → 320×240); 0 = auto, images ~320 px wide
    extra: list[str] = field(default_factory=list)  # render folders or `fastunc select` files of views to add
    loss: str = "evidential"  # "evidential" (E-SCRNet) or "l1" (SCRNet baseline)
    lam: float = 0.01  # evidence regulariser weight λ of the NIG loss
    # optimiser steps of the first cycle (its LR schedule spans them); ~25 min at 320×240 on 2 AVX2 cores.  One
    # cycle of 4500 is worse than 3000 on RedKitchen ds2 (54.0 vs 62.2 % < 5 cm/5°), and 3000 + a second
    # 1500-step cycle reaches 74.2 %: docs/RESULTS.md, 2026-12-18 ninth session; hence ``restart``
    steps: int = 3000
    restart: float = 0.5  # a warm restart: after ``steps``, a second cycle of restart × steps steps with a fresh
    # Adam, its own LR schedule and no L1 phase (0 = one cycle); what finetuning the net on the real frames again does
    restarts: int | None = None  # how many such warm restarts follow the first cycle (each restart × steps
    # steps); None = auto (resolve_restarts): 1, or SPARSE_RESTARTS with fewer than SPARSE_FRAMES real frames
    minutes: float = 0.0  # wall-clock budget; > 0 stops early and compresses the LR schedule (each cycle in proportion)
    batch_size: int = 0  # images (or crops) per step; 0 = auto: round(8 / crop²), 8 whole images' pixels a step
    lr: float = 1e-3  # peak Adam learning rate (1-cycle: warm-up 5 %, cosine decay to 1 %)
    weight_decay: float = 0.0  # Adam weight decay
    width: int = 32  # net width (see NetConfig)
    head_width: int = 256  # width of the 1×1 layers
    aug_rotation_deg: float = 10.0  # max in-plane rotation
    aug_scale: float = 1.2  # scale drawn log-uniformly in [1/s, s]
    aug_brightness: float = 0.2  # additive brightness offset, fraction of 255
    aug_contrast: float = 0.2  # multiplicative contrast in [1 − c, 1 + c]
    aug_shift: float = 0.2  # max translation, fraction of the image size (0 = off): zero padding lets a CNN learn
    # absolute image position, shifts break that (docs/RESULTS.md, "E-SCRNet: the gap is generalisation")
    crop: float = 0.0  # training crops: side as a fraction of the image's (1 = whole images; 0 = auto: windows about
    # 160 px wide, so 0.5 at 320 px and whole images at <= 160 px). A random window of the augmented image: 0.5 with
    # 4× the batch costs the same pixels a step from 4× as many views (docs/RESULTS.md, "E-SCRNet in 30 minutes")
    max_color_var: float = 0.02  # rendered pixels with σ²_c over this are ignored
    max_depth_var: float = 0.05  # rendered pixels with σ²_z (m²) over this are ignored
    min_opacity: float = 0.5  # rendered pixels with accumulated opacity under this are ignored
    view_geometry: str = "tsdf"  # coordinates of rendered views: "tsdf" (real depth fused, ray-cast) or "render"
    tsdf_voxel: float = 0.0  # TSDF voxel (m); 0 = longest side of the scene box / 256, at least 1 cm
    tsdf_agree_m: float = 0.05  # with "tsdf": pixels whose render depth is further than this from the TSDF's are ignored
    view_color_tol: float = 0.0  # > 0: rendered pixels whose colour differs by more than this (mean |Δ| of 0..1 RGB)
    # from every one of the view's nearest real frames that sees the surface, or that none of them sees, are ignored
    view_color_frames: int = 4  # with view_color_tol: the real frames checked per view (nearest camera first)
    real_fraction: float = 0.5  # with rendered views: share of each batch drawn from the real frames (0 = uniform)
    l1_warmup: float = 0.3  # evidential head: fraction of the steps trained with the L1 loss on γ first (the NIG
    # loss alone shrinks the gradients of far-off pixels: demo, 500 steps, median 141.7 cm without, 20.6 cm with)
    eval_split: str = "test"  # learning curve: split scored every eval_every steps ("" = none)
    eval_every: int = 0  # steps between learning-curve points (0 = steps / 10)
    eval_frames: int = 20  # evenly spaced frames of eval_split per point
    compile: bool = False  # torch.compile the net (start-up ~25 s; no gain measured on a 2-core AVX2 host)
    precision: str = "auto"  # "fp32", "bf16" (autocast) or "auto" (bf16 where the CPU has AVX512-BF16/AMX)
    init: str = ""  # checkpoint to finetune from ("" = train from scratch)
    resume: bool = False  # continue RUN/checkpoint.pt
    seed: int = 0  # seeds augmentation, batch order and the net's initialisation
    threads: int = 0  # torch CPU threads (0 = FASTUNC_THREADS or the available cores)
    ckpt_every: int = 500  # checkpoint every N steps (and at the end)
    log_every: int = 50  # history line every N steps

    def __post_init__(self):
        if self.loss not in ("evidential", "l1"):
            raise ValueError(f"loss: expected 'evidential' or 'l1', got {self.loss!r}")
        if self.view_geometry not in ("tsdf", "render"):
            raise ValueError(f"view_geometry: expected 'tsdf' or 'render', got {self.view_geometry!r}")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"precision: expected 'auto', 'fp32' or 'bf16', got {self.precision!r}")
        if self.view_color_tol < 0:
            raise ValueError(f"view_color_tol: must be >= 0, got {self.view_color_tol}")
        for name in ("every", "steps", "ckpt_every", "log_every", "eval_frames", "view_color_frames"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.restarts is not None and int(self.restarts) < 0:
            raise ValueError(f"restarts: must be >= 0 or None (auto), got {self.restarts}")
        for name in ("downscale", "eval_every", "threads", "batch_size"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if self.restart < 0:
            raise ValueError(f"restart: must be >= 0 (0 = one cycle), got {self.restart}")
        for name in ("real_fraction", "l1_warmup"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: must be in [0, 1], got {getattr(self, name)}")
        if self.aug_scale < 1.0:
            raise ValueError(f"aug_scale: must be >= 1, got {self.aug_scale}")
        if not 0.0 <= self.aug_shift < 1.0:
            raise ValueError(f"aug_shift: must be in [0, 1), got {self.aug_shift}")
        if not 0.0 <= self.crop <= 1.0:
            raise ValueError(f"crop: must be in [0, 1] (0 = auto), got {self.crop}")
        self.extra = [str(e) for e in self.extra]


@dataclass
class PredictConfig:
    """``fastunc scr predict``."""

    run: str  # run folder or checkpoint file
    scene: str  # scene folder
    out: str = ""  # output folder ("" = RUN/predict-SPLIT)
    split: str = "test"  # split to predict
    every: int = 1  # every K-th frame
    downscale: int = 0  # 0 = the checkpoint's training downscale
    previews: bool = True  # write inferno PNG previews of the uncertainties
    threads: int = 0  # torch CPU threads (0 = FASTUNC_THREADS or the available cores)


# ----------------------------------------------------------------------------------------------
# data


@dataclass
class ViewTargets:
    """One training view, cropped to a multiple of the output stride.

    ``rgb`` [H, W, 3] uint8; ``coords`` [H, W, 3] float32 scene coordinates relative to the scene
    centre (NaN where invalid); ``weight`` [H, W] float32 κ, 0 where the pixel is ignored.
    """

    name: str
    rgb: np.ndarray
    coords: np.ndarray
    weight: np.ndarray


def _crop_hw(H: int, W: int) -> tuple[int, int]:
    return H - H % STRIDE, W - W % STRIDE


def frame_targets(frame, center: np.ndarray, weight: np.ndarray | None = None) -> ViewTargets:
    """Full-resolution targets of a frame (``frame.rgb``, ``.depth``, ``.K``, ``.c2w``, ``.name``).

    Args:
        frame: a :class:`fastunc.scene.Frame` (or anything with those attributes).
        center: [3] scene centre (world, m) subtracted from the coordinates.
        weight: [H, W] per-pixel κ (0 = ignore); ``None``: 1 where the depth is valid.
    """
    H, W = _crop_hw(*frame.depth.shape)
    pts = backproject(frame.depth, frame.K, frame.c2w)[:H, :W] - np.asarray(center, np.float32)
    valid = np.isfinite(pts).all(-1)
    w = np.ones((H, W), np.float32) if weight is None else np.asarray(weight, np.float32)[:H, :W]
    w = np.where(valid, w, 0.0).astype(np.float32)
    return ViewTargets(frame.name, np.ascontiguousarray(frame.rgb[:H, :W]), pts.astype(np.float32), w)


def load_frames(scene: str | Path, split: str, every: int, downscale: int):
    """Frames of a scene split via :func:`fastunc.scene.load_scene` (errors name the scene)."""

    path = Path(scene)
    if not path.exists():
        raise FileNotFoundError(f"scene not found: {path}")
    return load_scene(path, downscale=downscale, split=split, every=every).frames


def load_render_views(render_dir: str | Path, center: np.ndarray, cfg: TrainConfig,
                      hw: tuple[int, int] | None = None, names: list[str] | None = None,
                      tsdf=None, real=None) -> list[ViewTargets]:
    """Rendered views of the render stage, with ignore masks and κ weights.

    ``render_dir`` is a frames-layout scene (``frame-XXXXXX.color.png``, ``.depth.png``, ``.pose.txt``,
    ``camera-intrinsics.txt``) plus per frame ``frame-XXXXXX.unc.npz`` holding float32 ``depth`` [H, W]
    (m), ``color_var`` [H, W], ``depth_var`` [H, W] (m²) and ``opacity`` [H, W], at the render's own
    resolution. The npz depth (exact) replaces the PNG's millimetres. Pixels with
    ``color_var > max_color_var``, ``depth_var > max_depth_var`` or ``opacity < min_opacity`` are
    ignored; the others weigh ``κ = exp(−2 (σ²_c + σ²_z))``.

    Args:
        hw: (H, W) of the real training frames; renders at an integer multiple of it are downscaled
            to it (RGB area-averaged, depth as :func:`fastunc.scene.downscale_frame`, variances and
            opacity area-averaged). ``None``: keep the render resolution.
        names: load only these views (frame names, e.g. ``frame-000003``); ``None``: all.
        tsdf: a :class:`fastunc.tsdf.TSDFVolume` of the real frames: the views' depth is ray-cast
            in it (at the training resolution) instead of taken from the render, and pixels where
            the TSDF has no surface or the render depth is more than ``cfg.tsdf_agree_m`` away from
            it (the colour then belongs to another surface) are ignored. ``None``: render depth.
        real: the real training frames (:class:`fastunc.scene.Frame`, at ``hw``); with
            ``cfg.view_color_tol > 0`` each view's pixels are checked against its
            ``cfg.view_color_frames`` nearest frames by :func:`fastunc.geometry.color_agreement`
            (at the view's depth: the TSDF's or the render's) and ignored unless one of them sees
            the surface with the same colour.
    """
    if cfg.view_color_tol > 0 and not real:
        raise ValueError("view_color_tol > 0 needs the real frames to check the views' colour against")
    root = Path(render_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"--extra: render folder not found: {root}")
    if names is not None and not names:
        log.warning("extra: no views chosen from %s", root)
        return []
    sc = load_scene(root, names=names)
    views = []
    for fr in sc.frames:
        unc_path = _find_unc(root, fr.name)
        unc = _read_unc(unc_path, fr.depth.shape)
        f = _render_factor(fr.hw, hw, root)
        if f > 1:
            fr.rgb, unc["depth"], fr.K = downscale_frame(fr.rgb, unc["depth"], fr.K, f)
            h, w = unc["depth"].shape
            for k in ("color_var", "depth_var", "opacity"):
                unc[k] = cv2.resize(unc[k][: h * f, : w * f], (w, h), interpolation=cv2.INTER_AREA)
        keep = ((unc["color_var"] <= cfg.max_color_var) & (unc["depth_var"] <= cfg.max_depth_var)
                & (unc["opacity"] >= cfg.min_opacity))
        depth = unc["depth"]
        if tsdf is not None:
            from .tsdf import depth_agreement

            depth = tsdf.raycast(fr.K, fr.c2w, *depth.shape)
            keep &= depth_agreement(depth, unc["depth"], cfg.tsdf_agree_m)
        if cfg.view_color_tol > 0:
            others = [(o.rgb, o.depth, o.K, o.c2w) for o in nearest_frames(real, fr.c2w, cfg.view_color_frames)]
            keep &= color_agreement(fr.rgb, depth, fr.K, fr.c2w, others, tol=cfg.view_color_tol)[1]
        kappa = np.where(keep, kappa_from_variance(unc["color_var"], unc["depth_var"]), 0.0)
        fr.depth = depth
        views.append(frame_targets(fr, center, kappa))
    log.info("extra: %d rendered views from %s (%.0f %% of pixels kept; depth from %s%s)", len(views), root,
             100.0 * np.mean([(v.weight > 0).mean() for v in views]), "the TSDF" if tsdf is not None else "the render",
             f"; colour checked against {cfg.view_color_frames} real frames" if cfg.view_color_tol > 0 else "")
    return views


def nearest_frames(frames, c2w, n: int) -> list:
    """The ``n`` frames whose cameras are nearest to ``c2w`` [4, 4] (:func:`fastunc.poses.nearest_poses`)."""
    return [frames[i] for i in nearest_poses(np.stack([f.c2w for f in frames]), c2w, n)]


def extra_source(entry: str | Path) -> tuple[Path, list[str] | None]:
    """What one ``--extra`` entry names: ``(render folder, view names or None for all)``.

    An entry is either a render-stage folder (all its views) or a selection file written by
    ``fastunc select`` (``*.json`` with ``render_dir`` — relative paths are relative to the file's
    folder — and ``selected_frames``, the chosen view names). A selection file copied away from its
    render folder falls back to its ``render_dir_abs`` (the absolute path it was written with).
    """
    p = Path(entry)
    if p.is_dir() or p.suffix != ".json":
        return p, None
    sel = read_json(p)
    if "render_dir" not in sel or not isinstance(sel.get("selected_frames"), list):
        raise ValueError(f"--extra {p}: not a selection file of `fastunc select` (needs render_dir and "
                         "selected_frames)")
    root = Path(sel["render_dir"])
    root = root if root.is_absolute() else p.parent / root
    if not root.is_dir() and sel.get("render_dir_abs") and Path(sel["render_dir_abs"]).is_dir():
        root = Path(sel["render_dir_abs"])
    if not root.is_dir():
        raise FileNotFoundError(f"--extra {p}: its render folder {sel['render_dir']!r} is not found relative to "
                                f"{p.parent}" + (f" nor at {sel['render_dir_abs']}" if sel.get("render_dir_abs") else ""))
    return root, [str(n) for n in sel["selected_frames"]]


def _render_factor(render_hw: tuple[int, int], hw: tuple[int, int] | None, root: Path) -> int:
    if hw is None or tuple(render_hw) == tuple(hw):
        return 1
    f = render_hw[0] // hw[0]
    if f < 1 or render_hw[0] != f * hw[0] or render_hw[1] != f * hw[1]:
        raise ValueError(f"--extra {root}: rendered views are {render_hw[1]}x{render_hw[0]}, not an integer "
                         f"multiple of the training frames' {hw[1]}x{hw[0]}")
    return f


def _find_unc(root: Path, name: str) -> Path:
    for p in (root / f"{name}.unc.npz", root / "frames" / f"{name}.unc.npz"):
        if p.exists():
            return p
    raise FileNotFoundError(f"{root}: missing uncertainty file {name}.unc.npz (render-stage output expected)")


def _read_unc(path: Path, hw: tuple[int, int]) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as z:
            unc = {k: np.asarray(z[k], np.float32) for k in ("depth", "color_var", "depth_var", "opacity")}
    except KeyError as e:
        raise ValueError(f"{path}: missing array {e} (need depth, color_var, depth_var, opacity)") from None
    except Exception as e:  # noqa: BLE001 - any unreadable file gets the same clear message
        raise ValueError(f"{path}: cannot read uncertainty npz ({e})") from None
    for k, a in unc.items():
        if a.shape != tuple(hw):
            raise ValueError(f"{path}: array {k!r} has shape {a.shape}, expected {tuple(hw)} (the rendered image's)")
    return unc


class SCRDataset:
    """Training samples ``(image, target coords, mask, weight)`` on the output grid, augmented.

    Augmentation (seeded by the generator passed to :meth:`sample`): in-plane rotation and scale
    about the image centre and a translation of up to ``aug_shift`` × (W, H) (the image is warped,
    the targets are looked up at the *source* pixel of each output cell, so they stay exact),
    brightness and contrast; with ``cfg.crop < 1`` a random window of the warped image, of side
    ``crop`` × (W, H) rounded down to the output stride (at least one cell), is what the net sees.

    ``sample`` returns ``image_B3HW`` float32 (0..255), ``coords_B3hw`` float32, ``mask_Bhw`` bool,
    ``weight_Bhw`` float32, where ``H, W`` are the image's (the crop's when augmenting with a crop)
    and ``h, w = H/8, W/8``.
    """

    def __init__(self, views: list[ViewTargets], cfg: TrainConfig):
        if not views:
            raise ValueError("SCRDataset: no views")
        self.views = views
        self.cfg = cfg

    def __len__(self) -> int:
        return len(self.views)

    def item(self, idx: int, rng: np.random.Generator | None) -> tuple[np.ndarray, ...]:
        """One sample (augmented if ``rng`` is given): image [3,H,W], coords [3,h,w], mask, weight [h,w]."""
        v = self.views[idx]
        H, W = v.weight.shape
        Ho, Wo = H, W  # size the net sees
        if rng is not None and 0.0 < self.cfg.crop < 1.0:  # (0: not resolved yet, whole images)
            Ho, Wo = (max(STRIDE, int(n * self.cfg.crop) // STRIDE * STRIDE) for n in (H, W))
        h, w = Ho // STRIDE, Wo // STRIDE
        img = v.rgb
        # output cell centres in (column, row) pixel-index coordinates
        ys, xs = np.meshgrid(np.arange(h) * STRIDE + STRIDE // 2, np.arange(w) * STRIDE + STRIDE // 2, indexing="ij")
        if rng is not None:
            c = self.cfg
            angle = rng.uniform(-c.aug_rotation_deg, c.aug_rotation_deg)
            scale = math.exp(rng.uniform(-math.log(c.aug_scale), math.log(c.aug_scale)))
            M = cv2.getRotationMatrix2D(((W - 1) / 2.0, (H - 1) / 2.0), angle, scale)
            if c.aug_shift > 0:
                M[:, 2] += rng.uniform(-c.aug_shift, c.aug_shift, 2) * (W, H)
            if (Ho, Wo) != (H, W):  # the window's corner in the warped image
                M[:, 2] -= (rng.integers(0, W - Wo + 1), rng.integers(0, H - Ho + 1))
            img = cv2.warpAffine(img, M, (Wo, Ho), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            Minv = cv2.invertAffineTransform(M)
            src_x = Minv[0, 0] * xs + Minv[0, 1] * ys + Minv[0, 2]
            src_y = Minv[1, 0] * xs + Minv[1, 1] * ys + Minv[1, 2]
            # a cell counts only where its source lies within the image (no blending with the border)
            inside = (src_x >= 0) & (src_x <= W - 1) & (src_y >= 0) & (src_y <= H - 1)
            xs, ys = np.rint(src_x).astype(np.int64), np.rint(src_y).astype(np.int64)
            contrast = rng.uniform(1 - c.aug_contrast, 1 + c.aug_contrast)
            bright = rng.uniform(-c.aug_brightness, c.aug_brightness) * 255.0
            imgf = img.astype(np.float32)
            mean = imgf.mean()
            imgf = np.clip((imgf - mean) * contrast + mean + bright, 0, 255)
        else:
            imgf = img.astype(np.float32)
            inside = np.ones(xs.shape, bool)
        xs_c, ys_c = np.clip(xs, 0, W - 1), np.clip(ys, 0, H - 1)
        weight = np.where(inside, v.weight[ys_c, xs_c], 0.0).astype(np.float32)
        coords = v.coords[ys_c, xs_c]
        mask = weight > 0
        coords = np.where(mask[..., None], coords, 0.0).astype(np.float32)
        return imgf.transpose(2, 0, 1), coords.transpose(2, 0, 1), mask, weight

    def sample(self, indices, rng: np.random.Generator | None) -> dict[str, torch.Tensor]:
        """A batch (see class docstring); ``rng=None`` disables augmentation."""
        items = [self.item(int(i), rng) for i in indices]
        img, coords, mask, weight = (np.stack(x) for x in zip(*items))
        return {
            "image_B3HW": torch.from_numpy(img).contiguous(memory_format=torch.channels_last),
            "coords_B3hw": torch.from_numpy(coords),
            "mask_Bhw": torch.from_numpy(mask),
            "weight_Bhw": torch.from_numpy(weight),
        }


# ----------------------------------------------------------------------------------------------
# checkpoints


def save_checkpoint(path: str | Path, payload: dict) -> None:
    """Atomic ``torch.save`` (:func:`fastunc.io.atomic_torch_save`)."""
    atomic_torch_save(path, payload)


def _ckpt_path(run: str | Path) -> Path:
    p = Path(run)
    return p / "checkpoint.pt" if p.is_dir() else p


def load_checkpoint(run: str | Path) -> tuple[SCRNet, dict]:
    """Rebuild the net of a run folder or checkpoint file from its own contents.

    Returns:
        ``(net, ckpt)`` with the net in eval mode; ``ckpt`` holds ``center`` [3], ``train_config``,
        ``net_config``, ``step`` and the optimiser state.

    Raises:
        FileNotFoundError / ValueError naming the file when it is missing, unreadable or not a
        fastunc SCR checkpoint.
    """
    path = _ckpt_path(run)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    ckpt = read_torch(path)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        raise ValueError(f"{path}: not a fastunc SCR checkpoint (format tag missing)")
    if ckpt.get("version") != CKPT_VERSION:
        raise ValueError(f"{path}: checkpoint version {ckpt.get('version')}, this fastunc reads {CKPT_VERSION}")
    try:
        net = SCRNet(NetConfig(**ckpt["net_config"]))
        net.load_state_dict(ckpt["state_dict"])
    except (KeyError, TypeError, RuntimeError) as e:
        raise ValueError(f"{path}: checkpoint does not match the SCRNet architecture ({e})") from None
    net.eval()
    return net, ckpt


# ----------------------------------------------------------------------------------------------
# training


def _coord_spread(views: list[ViewTargets]) -> float:
    """Root-mean-square (m, pooled over x, y, z) of the views' valid targets about the scene centre."""
    pts = np.concatenate([v.coords[::8, ::8][v.weight[::8, ::8] > 0] for v in views])
    if len(pts) == 0:
        raise ValueError("no valid target coordinates in the training views (all depth invalid?)")
    return float(max(np.sqrt(np.mean(pts.astype(np.float64) ** 2)), 1e-3))


class _BatchOrder:
    """Image indices of each batch: views ``0 .. n_real-1`` are real frames, the next ``n_extra`` rendered.

    Each source is drawn without replacement from its own reshuffled queue (one epoch after the
    other). With rendered views and ``real_fraction > 0`` a batch holds
    ``max(1, round(real_fraction · B))`` real frames and the rest rendered views (so the real
    frames are not diluted by however many views were added); otherwise all views are one pool.
    """

    def __init__(self, n_real: int, n_extra: int, batch_size: int, real_fraction: float):
        self.B = batch_size
        if n_extra > 0 and real_fraction > 0:
            n_r = min(batch_size, max(1, int(round(real_fraction * batch_size))))
            self.parts = [(0, n_real, n_r), (n_real, n_extra, batch_size - n_r)]
        else:
            self.parts = [(0, n_real + n_extra, batch_size)]
        self.queues = [np.empty(0, np.int64) for _ in self.parts]

    def next(self, rng: np.random.Generator) -> np.ndarray:
        out = []
        for i, (start, n, take) in enumerate(self.parts):
            if take == 0:
                continue
            while len(self.queues[i]) < take:
                self.queues[i] = np.concatenate([self.queues[i], start + rng.permutation(n)])
            out.append(self.queues[i][:take])
            self.queues[i] = self.queues[i][take:]
        return np.concatenate(out)


def _eval_frames(cfg: TrainConfig) -> list:
    """The learning curve's frames: ``cfg.eval_frames`` evenly spaced of ``cfg.eval_split`` (none if
    the split is off or the scene has no such split)."""
    if not cfg.eval_split:
        return []
    try:  # only the chosen frames are read (not the whole split)
        return load_spaced(cfg.scene, cfg.eval_split, cfg.eval_frames, downscale=cfg.downscale)
    except ValueError as e:  # no such split, or no frame with valid depth
        log.info("learning curve off: %s", e)
        return []


def learning_curve_point(net: SCRNet, center, frames) -> dict:
    """Localize ``frames`` with ``net`` (confident 60 % for the evidential head, all cells for L1):
    ``median_t_cm``, ``median_r_deg``, ``acc_5cm_5deg`` (%) and ``coord_l1_m`` (mean L1 of the
    predicted scene coordinates over valid cells). Leaves the net in eval mode."""
    from .localize import LocalizeConfig, localize_frames, summarize_errors

    net.eval()
    lc = LocalizeConfig(run="", scene="", mode="confident" if net.evidential else "all", plots=False)
    with torch.no_grad():
        recs = localize_frames(net, {"center": center}, frames, lc, progress=False)
    s = summarize_errors(np.array([r["t_err_m"] for r in recs]), np.array([r["r_err_deg"] for r in recs]))
    return {"median_t_cm": s["median_t_cm"], "median_r_deg": s["median_r_deg"], "acc_5cm_5deg": s["acc_5cm_5deg"],
            "coord_l1_m": float(np.nanmean([r["coord_l1_m"] for r in recs]))}


def read_curve(run: str | Path) -> list[dict]:
    """The learning-curve points of a run folder (``RUN/curve.jsonl``), in step order ([] if none)."""
    path = Path(run) / "curve.jsonl"
    if not path.is_file():
        return []
    pts = {}
    for line in path.read_text().splitlines():
        if line.strip():
            p = json.loads(line)
            pts[int(p["step"])] = p  # a resumed run may repeat a step: the last one counts
    return [pts[k] for k in sorted(pts)]


def plot_curves(curves: dict[str, list[dict]], out: str | Path, title: str,
                styles: dict[str, dict] | None = None) -> list[Path]:
    """``out``-median.png / ``out``-l1.png (+ PDFs): median translation error (cm) and scene-coordinate
    L1 (m) over steps, one line per label of ``curves`` (label -> curve points with an absolute
    ``step``); ``styles``: label -> line keywords (:func:`fastunc.plots.plot_learning_curve`)."""
    from .plots import plot_learning_curve

    out = Path(out)
    curves = {k: v for k, v in curves.items() if v}
    if not curves:
        return []
    paths = []
    for key, suffix, ylabel in (("median_t_cm", "median", "median translation error (cm)"),
                                ("coord_l1_m", "l1", "scene-coordinate L1 (m)")):
        paths.append(plot_learning_curve(out.with_name(f"{out.name}-{suffix}.png"),
                                         {k: ([p["step"] for p in v], [p[key] for p in v]) for k, v in curves.items()},
                                         ylabel=ylabel, title=title, logy=True,
                                         styles={k: v for k, v in (styles or {}).items() if k in curves}))
    return paths


def cycles(cfg: TrainConfig) -> list[int]:
    """Steps of each LR cycle of a training: ``[steps]``, or ``[steps]`` followed by ``restarts`` cycles of
    ``round(restart × steps)`` (``restarts`` resolved: :func:`resolve_restarts`)."""
    if cfg.restarts is None:
        raise ValueError("cycles: restarts is auto (None); resolve it first (resolve_restarts)")
    second = int(round(cfg.restart * cfg.steps))
    return [int(cfg.steps)] + ([second] * int(cfg.restarts) if second > 0 else [])


def _lr_factor(progress: float) -> float:
    """1-cycle schedule: linear warm-up over the first 5 %, cosine decay to 1 % of the peak."""
    if progress < 0.05:
        return 0.1 + 0.9 * progress / 0.05
    p = min(1.0, (progress - 0.05) / 0.95)
    return 0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * p))


def auto_downscale(scene: str | Path, split: str, width: int = 320) -> int:
    """The downscale that brings a scene's images closest to ``width`` pixels wide (at least 1).

    Reads one frame of ``split``: 640×480 7-Scenes frames give 2, the 160×120 demo frames 1.
    """
    fr = load_frames(scene, split, 10**9, 1)[0]
    return max(1, int(round(fr.rgb.shape[1] / width)))


#: ``crop = 0`` (auto): training windows about this many pixels wide.
AUTO_CROP_PX = 160
#: ``batch_size = 0`` (auto): a step sees this many whole images' worth of pixels.
AUTO_BATCH_IMAGES = 8


def resolve_batch(cfg: TrainConfig, width: int, images: int = AUTO_BATCH_IMAGES) -> TrainConfig:
    """``cfg`` with ``crop`` and ``batch_size`` resolved for training images ``width`` pixels wide.

    ``crop = 0``: ``min(1, AUTO_CROP_PX / width)`` (0.5 for 320-px images, 1 for the 160-px demo);
    ``batch_size = 0``: ``round(images / crop²)`` (with the default 8: 32 crops of half the side, or 8
    whole images — the same pixels a step).  Measured at 320×240 on RedKitchen: 32 half-side crops beat 8
    whole images in the same 30 minutes (docs/RESULTS.md, "E-SCRNet in 30 minutes").
    """
    crop = cfg.crop or min(1.0, AUTO_CROP_PX / float(width))
    batch = cfg.batch_size or max(1, int(round(images / crop**2)))
    return dataclasses.replace(cfg, crop=crop, batch_size=batch)


#: Fewer real frames than this and the auto ``restarts`` is SPARSE_RESTARTS: measured on RedKitchen ds2, a
#: base on 125 frames is on its plateau after 3000 + 1500 steps (one more real-only cycle moves the test
#: median by −0.02 to −0.13 cm), one on 32 frames is not (−0.48 to −0.62 cm; after a third cycle −0.26 on
#: average, after a fourth +0.07); the third cycle makes both arms and the views' margin best (a fourth is on
#: the plateau but 0.3–1.9 points lower at 5 cm): docs/RESULTS.md, fourteenth session.
SPARSE_FRAMES = 64
SPARSE_RESTARTS = 2


def resolve_restarts(cfg: TrainConfig, n_real: int) -> TrainConfig:
    """``cfg`` with ``restarts = None`` (auto) resolved for ``n_real`` real training frames: 1 warm
    restart, or :data:`SPARSE_RESTARTS` below :data:`SPARSE_FRAMES` frames.  A set value is kept."""
    if cfg.restarts is not None:
        return cfg
    return dataclasses.replace(cfg, restarts=SPARSE_RESTARTS if n_real < SPARSE_FRAMES else 1)


def resolve_precision(precision: str) -> str:
    """``"bf16"`` or ``"fp32"``: ``"auto"`` is bf16 only where the CPU computes it natively
    (AVX512-BF16 or AMX); elsewhere bf16 is emulated and slower than fp32 (measured on an AVX2
    host: 8.4 s vs 0.72 s per RedKitchen step, scripts/bench_scr_step.py)."""
    native = any(getattr(torch.cpu, name, lambda: False)() for name in ("_is_avx512_bf16_supported",
                                                                         "_is_amx_tile_supported"))
    if precision == "auto":
        return "bf16" if native else "fp32"
    if precision == "bf16" and not native:
        log.warning("precision bf16: this CPU has no AVX512-BF16/AMX; bf16 is emulated and slower than fp32")
    return precision


def _loss_and_error(net, batch: dict, lam: float, *, evidential: bool, l1: bool = False,
                    bf16: bool = False) -> tuple[torch.Tensor, float]:
    """Loss of one batch (``l1``: the L1 loss on γ even for the evidential head) and the batch's
    median coordinate error (m). ``net`` may be a compiled module, hence ``evidential`` passed in."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        raw = net(batch["image_B3HW"])
    raw = raw.float()
    mask, weight, target = batch["mask_Bhw"], batch["weight_Bhw"], batch["coords_B3hw"]
    if evidential and not l1:
        loss = evidential_loss(raw, target, mask, weight, lam=lam)
    else:
        loss = l1_loss(raw[:, :3], target, mask, weight)
    with torch.no_grad():
        err = (raw[:, :3] - target).norm(dim=1)[mask]
        med = float(err.median()) if err.numel() else float("nan")
    return loss, med


def run_train(cfg: TrainConfig) -> Path:
    """Train (or resume / finetune) an (E-)SCRNet; returns the run folder.

    Phases are timed and logged. The net, optimiser, step and the augmentation RNG are
    checkpointed every ``cfg.ckpt_every`` steps and at the end.
    """
    t0 = time.perf_counter()
    torch_threads(cfg.threads)
    run = Path(cfg.out)
    ckpt_file = run / "checkpoint.pt"
    resume_ckpt = None
    if cfg.resume:
        if not ckpt_file.exists():
            raise FileNotFoundError(f"--resume: no checkpoint in {run}")
        _, resume_ckpt = load_checkpoint(ckpt_file)
    init_net, init_ckpt = (None, None)
    if cfg.init and resume_ckpt is None:
        init_net, init_ckpt = load_checkpoint(cfg.init)

    if cfg.downscale == 0:
        src_tc = (resume_ckpt or init_ckpt or {}).get("train_config") or {}
        ds = int(src_tc.get("downscale") or 0) or auto_downscale(cfg.scene, cfg.split)
        cfg = dataclasses.replace(cfg, downscale=ds)
        log.info("downscale: %d (auto: images about 320 px wide%s)", ds, ", the checkpoint's" if src_tc else "")
    frames = load_frames(cfg.scene, cfg.split, cfg.every, cfg.downscale)
    if resume_ckpt is not None:  # a resumed run keeps what it started with (no crop key: whole images)
        tc = resume_ckpt.get("train_config") or {}
        cfg = dataclasses.replace(cfg, crop=cfg.crop or float(tc.get("crop") or 1.0),
                                  batch_size=cfg.batch_size or int(tc.get("batch_size") or 0))
        if cfg.restarts is None:  # auto: the count the run started with (checkpoints from before the field: 1)
            cfg = dataclasses.replace(cfg, restarts=int(tc.get("restarts", 1)))
    cfg = resolve_restarts(resolve_batch(cfg, frames[0].rgb.shape[1]), len(frames))
    log.info("batch: %d %s a step", cfg.batch_size,
             "whole images" if cfg.crop >= 1.0 else f"crops of {cfg.crop:.2f} × the side")
    src = resume_ckpt or init_ckpt
    center = np.asarray(src["center"], np.float64) if src else np.mean(scene_bounds(frames), axis=0)
    views = [frame_targets(f, center) for f in frames]
    tsdf = None
    if cfg.extra and cfg.view_geometry == "tsdf":
        from .tsdf import fuse_tsdf

        tsdf = fuse_tsdf(frames, voxel=cfg.tsdf_voxel, progress=True)
    for d in cfg.extra:
        root, names = extra_source(d)
        views += load_render_views(root, center, cfg, hw=frames[0].hw, names=names, tsdf=tsdf, real=frames)
    eval_frames = _eval_frames(cfg)
    t_data = time.perf_counter() - t0
    log.info("data: %d views (%d real) of %s in %.1f s; centre %s", len(views), len(frames), cfg.scene,
             t_data, np.round(center, 3).tolist())

    torch.manual_seed(cfg.seed)
    head = "evidential" if cfg.loss == "evidential" else "l1"
    if init_net is not None:
        if init_net.cfg.head != head:
            raise ValueError(f"--init {cfg.init}: checkpoint head {init_net.cfg.head!r} != --loss {cfg.loss!r}")
        net = init_net
    elif resume_ckpt is not None:  # the run's own architecture, whatever the options say
        net = SCRNet(NetConfig(**resume_ckpt["net_config"]))
    else:
        coord_scale = _coord_spread(views)
        net = SCRNet(NetConfig(head=head, width=cfg.width, head_width=cfg.head_width, coord_scale=coord_scale))
    net = net.to(memory_format=torch.channels_last).train()
    precision = resolve_precision(cfg.precision)
    fwd = torch.compile(net) if cfg.compile else net
    log.info("precision %s%s", precision, ", torch.compile" if cfg.compile else "")
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    lengths = cycles(cfg)
    total = sum(lengths)
    step, elapsed0 = 0, 0.0
    cycle, cycle_start = 0, 0  # the LR cycle running and the step it started at
    if resume_ckpt is not None:
        net.load_state_dict(resume_ckpt["state_dict"])
        opt.load_state_dict(resume_ckpt["optimizer"])
        rng.bit_generator.state = resume_ckpt["rng_state"]
        step, elapsed0 = int(resume_ckpt["step"]), float(resume_ckpt.get("train_seconds", 0.0))
        cycle, cycle_start = int(resume_ckpt.get("cycle", 0)), int(resume_ckpt.get("cycle_start", 0))
        if cycle >= len(lengths):
            raise ValueError(f"--resume: {ckpt_file} is in LR cycle {cycle + 1}, but restart={cfg.restart}, "
                             f"restarts={cfg.restarts} "
                             f"gives {len(lengths)} cycle(s)")
        log.info("resume: %s at step %d (cycle %d/%d)", ckpt_file, step, cycle + 1, len(lengths))

    run.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run / "config.json", asdict(cfg))
    ds = SCRDataset(views, cfg)
    budget = cfg.minutes * 60.0

    def save(final: bool) -> None:
        save_checkpoint(ckpt_file, {
            "format": CKPT_FORMAT, "version": CKPT_VERSION, "net_config": net.config_dict(),
            "train_config": asdict(cfg), "center": center.tolist(), "step": step,
            "train_seconds": elapsed0 + now() - t_start - eval_s, "final": final,
            "state_dict": net.state_dict(), "optimizer": opt.state_dict(), "rng_state": rng.bit_generator.state,
            "n_views": len(views), "n_real": len(frames), "precision": precision, "cycle": cycle,
            "cycle_start": cycle_start,
            "batch_queues": [q.tolist() for q in batches.queues],  # a resumed run draws the same batches
        })

    t_start = now()
    batches = _BatchOrder(len(frames), len(views) - len(frames), cfg.batch_size, cfg.real_fraction)
    if resume_ckpt is not None and len(resume_ckpt.get("batch_queues", [])) == len(batches.queues):
        batches.queues = [np.asarray(q, np.int64) for q in resume_ckpt["batch_queues"]]
    eval_every = cfg.eval_every or max(1, total // 10)
    eval_s = 0.0  # wall time of learning-curve points (not counted in the training time budget)

    def curve_point() -> None:
        nonlocal eval_s
        t = now()
        point = {"step": step, "seconds": round(elapsed0 + t - t_start - eval_s, 2),
                 **learning_curve_point(net, center, eval_frames)}
        net.train()
        with open(run / "curve.jsonl", "a") as fh:
            fh.write(json.dumps(point) + "\n")
        eval_s += now() - t

    hist = open(run / "history.jsonl", "a")
    bar = progress_bar(total=total, initial=step, desc=f"scr train ({cfg.loss})", unit="step")

    def cycle_progress(elapsed: float) -> float:
        """How far the running cycle is, 0..1: by its steps, or by its share of the time budget (each
        cycle's window of the budget is proportional to its steps)."""
        p = (step - cycle_start) / lengths[cycle]
        if budget > 0:
            t0 = budget * sum(lengths[:cycle]) / total
            p = max(p, (elapsed - t0) / (budget * lengths[cycle] / total))
        return p

    try:
        if eval_frames and step == 0:
            curve_point()
        while True:
            elapsed = elapsed0 + now() - t_start - eval_s
            if budget > 0 and elapsed >= budget:
                if step < total:
                    log.info("time budget of %.1f min reached at step %d", cfg.minutes, step)
                break
            progress = cycle_progress(elapsed)
            if progress >= 1.0:
                if cycle + 1 == len(lengths):
                    break
                cycle, cycle_start = cycle + 1, step  # the warm restart: a fresh Adam and LR schedule
                opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
                log.info("restart at step %d: LR cycle %d/%d of %d steps", step, cycle + 1, len(lengths),
                         lengths[cycle])
                progress = cycle_progress(elapsed)
            follow_grant()  # under the pipeline's local engine: take cores other stages freed
            for g in opt.param_groups:
                g["lr"] = cfg.lr * _lr_factor(progress)
            idx = batches.next(rng)
            loss, med = _loss_and_error(fwd, ds.sample(idx, rng), cfg.lam, evidential=net.evidential,
                                        l1=cycle == 0 and progress < cfg.l1_warmup, bf16=precision == "bf16")
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite loss at step {step}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            bar.update(1)
            if step % cfg.log_every == 0 or step == 1:
                bar.set_postfix(loss=f"{loss.item():.3f}", med_err=f"{med:.3f}m")
                hist.write(json.dumps({"step": step, "loss": loss.item(), "median_coord_err_m": med,
                                       "lr": opt.param_groups[0]["lr"], "seconds": round(elapsed, 2)}) + "\n")
                hist.flush()
            if eval_frames and (step % eval_every == 0 or step == total):
                curve_point()
            if step % cfg.ckpt_every == 0:
                save(final=False)
        if eval_frames and step % eval_every != 0 and step < total:
            curve_point()  # stopped by the time budget: the curve ends where the net does
    finally:
        bar.close()
        hist.close()
    save(final=step >= total)
    if eval_frames:
        plot_curves({cfg.out: read_curve(run)}, run / "curve", f"E-SCRNet learning curve ({cfg.eval_split} split, "
                    f"{len(eval_frames)} frames)")
    t_train = now() - t_start - eval_s
    log.info("train: %d steps in %.1f s (%.3f s/step); data %.1f s; checkpoint %s", step, t_train,
             t_train / max(1, step), t_data, ckpt_file)
    return run


# ----------------------------------------------------------------------------------------------
# prediction


def predict_frame(net: SCRNet, rgb: np.ndarray, center) -> dict[str, np.ndarray]:
    """Predict one image: world coordinates and (evidential head) uncertainties on the output grid.

    Args:
        net: an :class:`SCRNet` in eval mode.
        rgb: [H, W, 3] uint8 (cropped to a multiple of 8 here, from the top-left so K is unchanged).
        center: [3] scene centre of the checkpoint.

    Returns:
        ``coords`` [h, w, 3] float32 world coordinates (m), ``pixels`` [h, w, 2] float64 cell centres
        (x, y) in input pixels, and for the evidential head ``epistemic`` / ``aleatoric`` [h, w, 3].
    """
    H, W = _crop_hw(*rgb.shape[:2])
    x = torch.from_numpy(np.ascontiguousarray(rgb[:H, :W].transpose(2, 0, 1)))[None].float()
    out = net.predict(x.contiguous(memory_format=torch.channels_last))
    res = {k: v[0].permute(1, 2, 0).numpy().astype(np.float32) for k, v in out.items()}
    res["coords"] = res["coords"] + np.asarray(center, np.float32)
    res["pixels"] = SCRNet.cell_centers(H // STRIDE, W // STRIDE)
    return res


def uncertainty_preview(unc_hw3: np.ndarray, lo: float, hi: float, scale: int = STRIDE) -> np.ndarray:
    """Inferno RGB preview of the mean-over-xyz uncertainty on a log scale between ``lo`` and ``hi``."""
    u = np.log10(np.maximum(unc_hw3.mean(-1), 1e-12))
    u8 = np.clip((u - lo) / max(hi - lo, 1e-6) * 255.0, 0, 255).astype(np.uint8)
    img = cv2.applyColorMap(u8, cv2.COLORMAP_INFERNO)[..., ::-1]
    return cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)


def run_predict(cfg: PredictConfig) -> Path:
    """Write ``<name>.scr.npz`` per frame (coords, epistemic, aleatoric, pixels) and inferno previews."""
    torch_threads(cfg.threads)
    net, ckpt = load_checkpoint(cfg.run)
    tc = ckpt["train_config"]
    frames = load_frames(cfg.scene, cfg.split, cfg.every, cfg.downscale or int(tc["downscale"]))
    out = Path(cfg.out) if cfg.out else _ckpt_path(cfg.run).parent / f"predict-{cfg.split}"
    out.mkdir(parents=True, exist_ok=True)
    preds = []
    for fr in progress_bar(frames, desc="scr predict", unit="frame"):
        res = predict_frame(net, fr.rgb, ckpt["center"])
        atomic_save_npz(out / f"{fr.name}.scr.npz", **res)
        preds.append((fr.name, res))
    if cfg.previews and net.evidential:
        for key in ("epistemic", "aleatoric"):
            logs = np.log10(np.maximum(np.concatenate([r[key].mean(-1).ravel() for _, r in preds]), 1e-12))
            lo, hi = np.percentile(logs, [1, 99])
            for name, r in preds:
                atomic_write_png(out / f"{name}.{key}.png", uncertainty_preview(r[key], lo, hi))
    log.info("predict: %d frames → %s", len(preds), out)
    return out


# ----------------------------------------------------------------------------------------------
# CLI


def _train_cmd(args: argparse.Namespace) -> int:
    d = TrainConfig(scene="")
    cfg = TrainConfig(
        scene=args.scene, out=args.out, split=args.split, every=args.every, downscale=args.downscale,
        extra=args.extra or [], loss=args.loss, lam=args.lam, steps=args.steps,
        restart=(0.0 if args.init else d.restart) if args.restart is None else args.restart, restarts=args.restarts,
        minutes=args.minutes, batch_size=args.batch_size, lr=args.lr, width=args.width, init=args.init or "",
        resume=args.resume, seed=args.seed, threads=args.threads,
        max_color_var=args.max_color_var, max_depth_var=args.max_depth_var, min_opacity=args.min_opacity,
        view_geometry=args.view_geometry, real_fraction=args.real_fraction, l1_warmup=args.l1_warmup,
        view_color_tol=args.view_color_tol, view_color_frames=args.view_color_frames,
        eval_split=args.eval_split, eval_every=args.eval_every, compile=args.compile, precision=args.precision,
        aug_rotation_deg=args.aug_rotation_deg, aug_scale=args.aug_scale, aug_shift=args.aug_shift,
        crop=args.crop,
    )
    run_train(cfg)
    return 0


def _predict_cmd(args: argparse.Namespace) -> int:
    run_predict(PredictConfig(run=args.run, scene=args.scene, out=args.out or "", split=args.split,
                              every=args.every, threads=args.threads))
    return 0


def register_cli(subparsers) -> None:
    """``fastunc scr train|predict``."""
    d = TrainConfig(scene="")
    scr = subparsers.add_parser("scr", help="scene coordinate regression (E-SCRNet): train, predict")
    sub = scr.add_subparsers(dest="scr_command", metavar="SUBCOMMAND", required=True)

    t = sub.add_parser("train", help="train E-SCRNet (or the L1 SCRNet baseline) on a scene")
    t.add_argument("scene", help="scene folder")
    t.add_argument("--out", default=d.out, help="run folder (default %(default)s)")
    t.add_argument("--split", default=d.split)
    t.add_argument("--every", type=int, default=d.every, help="every K-th frame (default %(default)s)")
    t.add_argument("--downscale", type=int, default=d.downscale,
                   help="image downscale (default: auto, images about 320 px wide: 2 for 640x480, 1 for 160x120)")
    t.add_argument("--extra", action="append", metavar="RENDER_DIR|SELECTION.json",
                   help="add rendered views: a render-stage folder (all views) or a `fastunc select` "
                   "selection file (its selected views); repeatable")
    t.add_argument("--loss", choices=("evidential", "l1"), default=d.loss)
    t.add_argument("--lam", type=float, default=d.lam, help="NIG evidence regulariser λ")
    t.add_argument("--steps", type=int, default=d.steps, help="steps of the first LR cycle")
    t.add_argument("--restart", type=float, default=None,
                   help=f"a second LR cycle of RESTART × steps steps (fresh Adam, no L1 phase) after the first; "
                        f"0 = one cycle (default {d.restart}, or 0 with --init: a finetuning is one cycle)")
    t.add_argument("--restarts", type=int, default=d.restarts,
                   help=f"how many warm-restart cycles of RESTART × steps follow the first (default: auto, 1, or "
                        f"{SPARSE_RESTARTS} with fewer than {SPARSE_FRAMES} real frames)")
    t.add_argument("--minutes", type=float, default=d.minutes, help="wall-clock budget (0: none)")
    t.add_argument("--batch-size", type=int, default=d.batch_size,
                   help="images (or crops) a step (default 0: auto, 8 whole images' pixels: 32 with --crop 0.5)")
    t.add_argument("--lr", type=float, default=d.lr)
    t.add_argument("--width", type=int, default=d.width)
    t.add_argument("--init", metavar="CKPT", help="finetune from this run/checkpoint")
    t.add_argument("--resume", action="store_true", help="continue RUN/checkpoint.pt")
    t.add_argument("--seed", type=int, default=d.seed)
    t.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads (default 0: FASTUNC_THREADS or the cores)")
    t.add_argument("--aug-rotation", type=float, default=d.aug_rotation_deg, dest="aug_rotation_deg",
                   help="max in-plane rotation, degrees (default %(default)s)")
    t.add_argument("--aug-scale", type=float, default=d.aug_scale,
                   help="scale drawn log-uniformly in [1/s, s] (default %(default)s)")
    t.add_argument("--aug-shift", type=float, default=d.aug_shift,
                   help="max translation, fraction of the image size (default %(default)s)")
    t.add_argument("--crop", type=float, default=d.crop,
                   help="train on random crops of this fraction of the image side (1: whole images; default 0: auto, "
                   "windows about 160 px wide)")
    t.add_argument("--max-color-var", type=float, default=d.max_color_var)
    t.add_argument("--max-depth-var", type=float, default=d.max_depth_var)
    t.add_argument("--min-opacity", type=float, default=d.min_opacity)
    t.add_argument("--view-geometry", choices=("tsdf", "render"), default=d.view_geometry,
                   help="scene coordinates of rendered views: real depth fused into a TSDF and ray-cast (default), "
                   "or the render's own depth")
    t.add_argument("--view-color-tol", type=float, default=d.view_color_tol,
                   help="with --extra: ignore rendered pixels whose colour differs by more than this (mean |Δ| "
                   "of 0..1 RGB) from each of the view's nearest real frames that sees them (default 0 = off)")
    t.add_argument("--view-color-frames", type=int, default=d.view_color_frames,
                   help="with --view-color-tol: real frames checked per view (default %(default)s)")
    t.add_argument("--real-fraction", type=float, default=d.real_fraction,
                   help="with --extra: share of each batch from the real frames (default %(default)s; 0 = uniform)")
    t.add_argument("--l1-warmup", type=float, default=d.l1_warmup,
                   help="fraction of the steps trained with L1 on the coordinates before the NIG loss")
    t.add_argument("--eval-split", default=d.eval_split,
                   help="split localized for the learning curve RUN/curve.jsonl (default %(default)s; '' = off)")
    t.add_argument("--eval-every", type=int, default=d.eval_every, help="steps between curve points (0: steps/10)")
    t.add_argument("--compile", action="store_true", help="torch.compile the net (no gain measured on 2 AVX2 cores)")
    t.add_argument("--precision", choices=("auto", "fp32", "bf16"), default=d.precision,
                   help="auto: bf16 autocast where the CPU has AVX512-BF16/AMX, else fp32")
    t.set_defaults(func=_train_cmd)

    p = sub.add_parser("predict", help="per-frame coordinate and uncertainty maps (.npz + previews)")
    p.add_argument("run", help="run folder or checkpoint")
    p.add_argument("scene", help="scene folder")
    p.add_argument("--split", default="test")
    p.add_argument("--every", type=int, default=1)
    p.add_argument("--out", help="output folder (default RUN/predict-SPLIT)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = FASTUNC_THREADS or the cores)")
    p.set_defaults(func=_predict_cmd)
