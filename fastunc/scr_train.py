"""Training of (E-)SCRNet (paper, Sec. III-B): the schedule, the loss and the run folder of
``fastunc scr train`` (its CLI: :mod:`fastunc.scr_cli`).

The data (frames, targets, rendered views with their masks and κ weights, the batch order) is
:mod:`fastunc.scr_data`'s; checkpoints and prediction are :mod:`fastunc.scr_predict`'s. The learning
curve is scored by a function the caller hands :func:`run_train` (the CLI and the pipeline hand it
:func:`fastunc.localizer.learning_curve_point`), so the trainer does not depend on the localizer.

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

import dataclasses
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .clock import now
from .evidential import evidential_loss, l1_loss
from .io import atomic_write_json, remove_stale_temps
from .progress import progress_bar
from .scene import load_spaced, scene_bounds
from .scr_data import (BatchOrder, SCRDataset, ViewTargets, extra_source, frame_targets, heldout_frames, load_frames,
                       load_render_views)
from .scr_net import NetConfig, SCRNet
from .scr_schedule import PLATEAU_START, RULES, Schedule
from .scr_predict import CKPT_FORMAT, CKPT_VERSION, load_checkpoint, save_checkpoint
from .threads import follow_grant, torch_threads

__all__ = ["TrainConfig", "CurvePoint", "run_train", "cycles", "resolve_batch", "resolve_restarts", "resolve_precision",
           "auto_downscale", "read_curve", "plot_curves"]

log = logging.getLogger(__name__)

#: A learning-curve scorer: ``(net in eval mode, scene centre [3], frames) -> {"median_t_cm",
#: "median_r_deg", "acc_5cm_5deg", "coord_l1_m"}`` (:func:`fastunc.localizer.learning_curve_point`).
CurvePoint = Callable[[SCRNet, np.ndarray, list], dict]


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
    batch_size: int = 0  # images (or crops) per step; 0 = auto: round(batch_images / crop²)
    batch_images: float = 8.0  # the auto batch_size: whole images' worth of pixels a step (8: 32 crops of half the side)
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
    freeze: int = 0  # the net's first N convolutions keep their weights (0 = all train): a finetuning lever, the
    # backward pass then stops at the first trainable layer (SCRNet.freeze)
    l1_warmup: float = 0.3  # evidential head: fraction of the steps trained with the L1 loss on γ first (the NIG
    # loss alone shrinks the gradients of far-off pixels: demo, 500 steps, median 141.7 cm without, 20.6 cm with)
    stop: str = "cap"  # "cap": the whole schedule that steps/restart/restarts set, cosine cycles; "plateau": each LR
    # cycle holds its peak LR until the validation error stops improving, then decays over val_anneal of its steps
    # and ends, and restarts stop when one gains nothing, within that cap (fastunc.scr_schedule). Not the default:
    # it fired on no base of RedKitchen ds2 or the demo, and cost the finetuning arms ~5 points (docs/RESULTS.md).
    # Validation: val_frames frames of the training split that ``every`` leaves out (a report under "cap")
    val_frames: int = 16  # validation frames (evenly spaced among the left-out ones; 0 = none: the cap runs)
    val_patience: int = 4  # observations (OBSERVATIONS a cycle) without a val_tol improvement that call the plateau
    val_tol: float = 0.01  # relative improvement of the validation error that counts
    val_anneal: float = 0.15  # "plateau": the LR decay's share of a cycle's steps (from the plateau, or the last ones)
    eval_split: str = "test"  # learning curve: split scored every eval_every steps ("" = none); a report, never
    # a training decision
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
        if self.stop not in RULES:
            raise ValueError(f"stop: expected one of {RULES}, got {self.stop!r}")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"precision: expected 'auto', 'fp32' or 'bf16', got {self.precision!r}")
        if self.view_color_tol < 0:
            raise ValueError(f"view_color_tol: must be >= 0, got {self.view_color_tol}")
        for name in ("every", "steps", "ckpt_every", "log_every", "eval_frames", "view_color_frames", "val_patience"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.restarts is not None and int(self.restarts) < 0:
            raise ValueError(f"restarts: must be >= 0 or None (auto), got {self.restarts}")
        for name in ("downscale", "eval_every", "threads", "batch_size", "val_frames", "freeze"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if self.restart < 0:
            raise ValueError(f"restart: must be >= 0 (0 = one cycle), got {self.restart}")
        for name in ("real_fraction", "l1_warmup", "val_tol", "val_anneal"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: must be in [0, 1], got {getattr(self, name)}")
        if not self.batch_images > 0:
            raise ValueError(f"batch_images: must be > 0, got {self.batch_images}")
        if self.aug_scale < 1.0:
            raise ValueError(f"aug_scale: must be >= 1, got {self.aug_scale}")
        if not 0.0 <= self.aug_shift < 1.0:
            raise ValueError(f"aug_shift: must be in [0, 1), got {self.aug_shift}")
        if not 0.0 <= self.crop <= 1.0:
            raise ValueError(f"crop: must be in [0, 1] (0 = auto), got {self.crop}")
        self.extra = [str(e) for e in self.extra]


# ----------------------------------------------------------------------------------------------
# training


def _coord_spread(views: list[ViewTargets]) -> float:
    """Root-mean-square (m, pooled over x, y, z) of the views' valid targets about the scene centre."""
    pts = np.concatenate([v.coords[::8, ::8][v.weight[::8, ::8] > 0] for v in views])
    if len(pts) == 0:
        raise ValueError("no valid target coordinates in the training views (all depth invalid?)")
    return float(max(np.sqrt(np.mean(pts.astype(np.float64) ** 2)), 1e-3))


def trainable(net: SCRNet) -> list[torch.nn.Parameter]:
    """The parameters the optimiser updates (all but those :meth:`SCRNet.freeze` fixed)."""
    return [p for p in net.parameters() if p.requires_grad]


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


def validation_error(net: SCRNet, views: list[ViewTargets]) -> float:
    """The plateau rule's validation value (m, lower is better): the mean over ``views`` of each view's
    median scene-coordinate error over its valid cells (net in eval mode, whole images, no augmentation)."""
    ds = SCRDataset(views, None)
    was_training = net.training
    net.eval()
    errs = []
    with torch.no_grad():
        for i in range(len(views)):
            b = ds.sample([i], None)
            raw = net(b["image_B3HW"]).float()
            err = (raw[:, :3] - b["coords_B3hw"]).norm(dim=1)[b["mask_Bhw"]]
            if err.numel():
                errs.append(float(err.median()))
    net.train(was_training)
    return float(np.mean(errs)) if errs else float("nan")


def read_curve(run: str | Path, name: str = "curve.jsonl") -> list[dict]:
    """The learning-curve points of a run folder (``RUN/curve.jsonl``; ``name="validation.jsonl"``: the
    plateau rule's observations), in step order ([] if none)."""
    path = Path(run) / name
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


def auto_downscale(scene: str | Path, split: str, width: int = 320) -> int:
    """The downscale that brings a scene's images closest to ``width`` pixels wide (at least 1).

    Reads one frame of ``split``: 640×480 7-Scenes frames give 2, the 160×120 demo frames 1.
    """
    fr = load_frames(scene, split, 10**9, 1)[0]
    return max(1, int(round(fr.rgb.shape[1] / width)))


#: ``crop = 0`` (auto): training windows about this many pixels wide.
AUTO_CROP_PX = 160


def resolve_batch(cfg: TrainConfig, width: int) -> TrainConfig:
    """``cfg`` with ``crop`` and ``batch_size`` resolved for training images ``width`` pixels wide.

    ``crop = 0``: ``min(1, AUTO_CROP_PX / width)`` (0.5 for 320-px images, 1 for the 160-px demo);
    ``batch_size = 0``: ``round(cfg.batch_images / crop²)`` (with the default 8: 32 crops of half the side, or 8
    whole images — the same pixels a step).  Measured at 320×240 on RedKitchen: 32 half-side crops beat 8 whole
    images in the same 30 minutes (docs/RESULTS.md, "E-SCRNet in 30 minutes").
    """
    crop = cfg.crop or min(1.0, AUTO_CROP_PX / float(width))
    batch = cfg.batch_size or max(1, int(round(cfg.batch_images / crop**2)))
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


def run_train(cfg: TrainConfig, curve_point: CurvePoint | None = None) -> Path:
    """Train (or resume / finetune) an (E-)SCRNet; returns the run folder.

    Phases are timed and logged. The net, optimiser, step and the augmentation RNG are
    checkpointed every ``cfg.ckpt_every`` steps and at the end. ``curve_point`` scores the
    learning curve (``RUN/curve.jsonl``) on ``cfg.eval_split``'s frames every ``cfg.eval_every``
    steps (:data:`CurvePoint`); ``None``: no curve, whatever ``eval_split`` says.
    """
    t0 = time.perf_counter()
    torch_threads(cfg.threads)
    run = Path(cfg.out)
    ckpt_file = run / "checkpoint.pt"
    resume_ckpt = None
    if cfg.resume:
        if not ckpt_file.exists() and not (run / "config.json").is_file():
            raise FileNotFoundError(f"--resume: no checkpoint in {run} (and no config.json: not an SCR run)")
        remove_stale_temps(run)  # a write the kill interrupted (a checkpoint it replaced is intact)
        if ckpt_file.exists():
            _, resume_ckpt = load_checkpoint(ckpt_file)
        else:  # stopped before its first checkpoint (a full disk, a kill): continuing it is starting it
            log.warning("%s: no checkpoint yet (the run stopped before its first): starting from step 0", run)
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
    eval_frames = _eval_frames(cfg) if curve_point is not None else []
    val_views = []  # the plateau rule's validation frames: left out of every batch by ``every``
    if cfg.val_frames > 0:
        val_views = [frame_targets(f, center) for f in
                     heldout_frames(cfg.scene, cfg.split, cfg.every, cfg.val_frames, cfg.downscale)]
        if not val_views:
            log.info("validation: no training-split frames left out by every=%d%s", cfg.every,
                     ": the schedule runs to its cap" if cfg.stop == "plateau" else "")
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
    if cfg.freeze:
        net.freeze(cfg.freeze)
        log.info("frozen: the first %d convolutions (%d of %d parameters train)", cfg.freeze,
                 sum(p.numel() for p in trainable(net)), sum(p.numel() for p in net.parameters()))
    precision = resolve_precision(cfg.precision)
    fwd = torch.compile(net) if cfg.compile else net
    log.info("precision %s%s", precision, ", torch.compile" if cfg.compile else "")
    opt = torch.optim.Adam(trainable(net), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    lengths = cycles(cfg)
    total = sum(lengths)  # the cap
    sched = Schedule(lengths, rule=cfg.stop, patience=cfg.val_patience, tol=cfg.val_tol, anneal=cfg.val_anneal,
                     first_start=max(PLATEAU_START, cfg.l1_warmup + 0.1) if cfg.l1_warmup > 0 else PLATEAU_START,
                     validated=bool(val_views))
    step, elapsed0 = 0, 0.0
    if resume_ckpt is not None:
        net.load_state_dict(resume_ckpt["state_dict"])
        opt.load_state_dict(resume_ckpt["optimizer"])
        rng.bit_generator.state = resume_ckpt["rng_state"]
        step, elapsed0 = int(resume_ckpt["step"]), float(resume_ckpt.get("train_seconds", 0.0))
        in_cycle = int(resume_ckpt.get("cycle", 0))  # 0-based: the running (or last) one
        if in_cycle >= len(lengths):
            raise ValueError(f"--resume: {ckpt_file} is in LR cycle {in_cycle + 1}, but restart={cfg.restart}, "
                             f"restarts={cfg.restarts} gives {len(lengths)} cycle(s)")
        if "schedule" in resume_ckpt:
            sched.load_state_dict(resume_ckpt["schedule"])
        else:  # a checkpoint from before the plateau rule
            sched.resume_legacy(in_cycle, int(resume_ckpt.get("cycle_start", 0)))
        sched.resume(step)  # a finished run: the steps a raised cap (or the budget) left
        log.info("resume: %s at step %d (cycle %d/%d)", ckpt_file, step, sched.index + 1, len(lengths))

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
            "n_views": len(views), "n_real": len(frames), "precision": precision,
            "cycle": sched.current_index, "cycle_start": sched.current.start,  # 0-based: the running (or last) one
            "schedule": sched.state_dict(), "stop": sched.summary(), "val_frames": [v.name for v in val_views],
            "batch_queues": [q.tolist() for q in batches.queues],  # a resumed run draws the same batches
        })

    t_start = now()
    batches = BatchOrder(len(frames), len(views) - len(frames), cfg.batch_size, cfg.real_fraction)
    if resume_ckpt is not None and len(resume_ckpt.get("batch_queues", [])) == len(batches.queues):
        batches.queues = [np.asarray(q, np.int64) for q in resume_ckpt["batch_queues"]]
    eval_every = cfg.eval_every or max(1, total // 10)
    eval_s = 0.0  # wall time of learning-curve points and validation (not counted in the training time budget)
    last_val: tuple[int, float] | None = None

    def validate() -> float:
        """The validation value at ``step`` (once per step), logged to RUN/validation.jsonl."""
        nonlocal eval_s, last_val
        if last_val is not None and last_val[0] == step:
            return last_val[1]
        t = now()
        value = validation_error(net, val_views)
        last_val = (step, value)
        with open(run / "validation.jsonl", "a") as fh:
            fh.write(json.dumps({"step": step, "cycle": sched.index + 1, "val_median_m": value,
                                 "lr": opt.param_groups[0]["lr"]}) + "\n")
        eval_s += now() - t
        return value

    def add_curve_point() -> None:
        nonlocal eval_s
        t = now()
        net.eval()
        point = {"step": step, "seconds": round(elapsed0 + t - t_start - eval_s, 2),
                 **curve_point(net, center, eval_frames)}
        net.train()
        with open(run / "curve.jsonl", "a") as fh:
            fh.write(json.dumps(point) + "\n")
        eval_s += now() - t

    hist = open(run / "history.jsonl", "a")
    bar = progress_bar(total=total, initial=step, desc=f"scr train ({cfg.loss})", unit="step")

    def cycle_progress(elapsed: float) -> float:
        """How far the running cycle is, 0..1: by its steps (:meth:`Schedule.progress`), or by its share of
        the time budget (each cycle's window of the budget is proportional to its cap steps)."""
        p = sched.progress(step)
        if budget > 0:
            c = sched.index
            t0 = budget * sum(lengths[:c]) / total
            p = max(p, (elapsed - t0) / (budget * lengths[c] / total))
        return p

    try:
        if eval_frames and step == 0:
            add_curve_point()
        while sched.cycle is not None:  # (None: a resumed run that had finished)
            elapsed = elapsed0 + now() - t_start - eval_s
            if budget > 0 and elapsed >= budget:
                log.info("time budget of %.1f min reached at step %d", cfg.minutes, step)
                sched.stop_budget(step, validate() if sched.validated else None)
                break
            progress = cycle_progress(elapsed)
            if progress >= 1.0:
                if not sched.end_cycle(step, validate() if sched.validated else None):
                    log.info("stop at step %d: %s", step, sched.stopped)
                    break
                opt = torch.optim.Adam(trainable(net), lr=cfg.lr, weight_decay=cfg.weight_decay)  # the warm restart:
                log.info("restart at step %d: LR cycle %d/%d of (at most) %d steps", step, sched.index + 1,
                         len(lengths), lengths[sched.index])  # a fresh Adam and LR schedule
                progress = cycle_progress(elapsed)
            follow_grant()  # under the pipeline's local engine: take cores other stages freed
            for g in opt.param_groups:
                g["lr"] = cfg.lr * sched.factor(progress)
            idx = batches.next(rng)
            loss, med = _loss_and_error(fwd, ds.sample(idx, rng), cfg.lam, evidential=net.evidential,
                                        l1=sched.index == 0 and progress < cfg.l1_warmup, bf16=precision == "bf16")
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
            if sched.due(step) and sched.observe(step, validate()):
                log.info("plateau at step %d (validation %.4f m): cycle %d anneals over %d steps", step,
                         last_val[1], sched.index + 1, sched.cycle.anneal_steps)
            if eval_frames and (step % eval_every == 0 or step == total):
                add_curve_point()
            if step % cfg.ckpt_every == 0:
                save(final=False)
        if eval_frames and step % eval_every != 0 and step != total:
            add_curve_point()  # stopped early (plateau, budget): the curve ends where the net does
    finally:
        bar.close()
        hist.close()
    save(final=sched.stopped != "budget")
    if eval_frames:
        plot_curves({cfg.out: read_curve(run)}, run / "curve", f"E-SCRNet learning curve ({cfg.eval_split} split, "
                    f"{len(eval_frames)} frames)")
    t_train = now() - t_start - eval_s
    log.info("train: %d steps (cap %d; %s) in %.1f s (%.3f s/step); data %.1f s; checkpoint %s", step, total,
             sched.stopped, t_train, t_train / max(1, step), t_data, ckpt_file)
    return run


