"""``fastunc eval RUN``: held-out quality of a U-NeRF fit and of its uncertainty.

Per held-out frame the model renders RGB, colour variance, z-depth and depth variance. We report
mean per-frame PSNR, depth MAE / RMSE over valid pixels (of the mean depth ``z = sum w t`` and, as
``median_depth_*``, of the median-depth render), and for colour and depth the AUSE of
the predicted variance (:mod:`fastunc.metrics`; per frame, then averaged) next to the AUSE of
a random ordering, plus the Spearman correlation of uncertainty and error over all pixels.
Colour error per pixel = mean over RGB of the squared error; depth error = squared z error.
Next to the raw PSNR (the headline) ``psnr_affine`` is the PSNR after a per-image affine colour fit of
the render to the ground truth (:func:`fastunc.metrics.affine_psnr`): the gap between the two is what
exposure and white balance cost, the rest is geometry and detail.  A fit with per-frame colour transforms
(``appearance = "affine"``) renders each held-out frame with the mean transform of its nearest training
cameras (``appearance = "nearest"``, the default: :func:`fastunc.frame_corrections.nearest_appearance`, from the pose
alone) and reports ``psnr_neutral``, the identity transform's, beside it (``appearance = "neutral"``
makes that the headline); ``psnr_affine`` does not depend on the choice.  A fit that refined its cameras is rendered
at each held-out pose moved into the field's world (:func:`fastunc.frame_corrections.transfer_to_world`).

With ``align_steps`` > 0 the held-out cameras are then also *aligned* to the frozen field (:func:`align_poses`,
BARF's test-time photometric pose optimisation): each frame's pose and an affine colour transform of its own
are fitted to its image, and the frames are rendered again there (``aligned``: PSNR raw, PSNR after the
per-image affine fit, depth error, how far the cameras moved).  It uses the held-out images, so it is an
oracle like ``psnr_affine``, never a headline: the gap it closes is what the held-out frames' own pose
errors (and the field's world offset) cost, as against what the field renders wrong.

With ``coverage`` the held-out pixels are split by what the training frames saw
(:func:`fastunc.geometry.color_agreement`'s ``seen``: the pixel's measured surface point lands in some
training frame on a valid depth within 5 cm, at the scene's poses), and the PSNR is pooled over each class —
``seen``, ``unseen`` (measured surface no training frame saw) and ``no_depth`` (no measured depth) — with
each class's share of the pixels: what a field can be asked to render against what it can only guess.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import torch

from .fit import load_run, preview_panel
from .fit_data import RayData
from .frame_corrections import FrameColorAffine, FramePoseCorrection, nearest_appearance, train_cameras, transfer_to_world
from .io import atomic_write_json, atomic_write_png
from .geometry import color_agreement
from .metrics import affine_psnr, ause, psnr, spearman
from .plots import plot_sparsification
from .progress import progress_bar
from .scene import load_scene, load_spaced
from .unerf import render_image, render_rays

log = logging.getLogger(__name__)

__all__ = ["EvalConfig", "evaluate", "align_poses", "APPEARANCES"]

APPEARANCES = ("nearest", "neutral")  # how a held-out frame is coloured (module docstring)


@dataclass
class EvalConfig:
    run: str  # fit run folder
    split: str = "test"  # held-out split of the run's scene
    max_frames: int = 50  # evenly spaced subset of the split (0 = all)
    ause_steps: int = 100  # sparsification fractions
    json: str | None = None  # output JSON (default RUN/eval/eval_<split>.json); its pictures go beside it
    seed: int = 0  # random-ordering baseline
    appearance: str = "nearest"  # colour of a held-out frame: "nearest" training cameras' transform, or "neutral"
    align_steps: int = 0  # test-time pose alignment steps (0 = off; module docstring)
    align_rays: int = 4096  # rays per alignment step, drawn over all held-out frames
    align_lr: float = 1e-3  # the poses' peak Adam learning rate (radians, metres; cosine decay to a tenth)
    coverage: bool = False  # split the PSNR by pixels the training frames saw / did not / without depth

    def __post_init__(self):
        if self.appearance not in APPEARANCES:
            raise ValueError(f"eval: appearance must be one of {APPEARANCES}, got {self.appearance!r}")
        if self.align_steps < 0:
            raise ValueError(f"eval: align_steps must be >= 0, got {self.align_steps}")
        if self.align_rays < 1:
            raise ValueError(f"eval: align_rays must be >= 1, got {self.align_rays}")
        if not self.align_lr > 0:
            raise ValueError(f"eval: align_lr must be > 0, got {self.align_lr}")


COVERAGE_CLASSES = ("seen", "unseen", "no_depth")
COVERAGE_DEPTH_TOL = 0.05  # m: a training frame sees a held-out pixel's surface point within this of its own depth


def coverage_masks(frames, train_frames) -> list[dict[str, np.ndarray]]:
    """Per held-out frame, ``{"seen", "unseen", "no_depth"}`` [H, W] bool masks (a partition of its pixels; see
    the module docstring), from each frame's measured depth and the training frames' (scene poses)."""
    others = [(t.rgb, t.depth, t.K, t.c2w) for t in train_frames]
    out = []
    for f in frames:
        seen, _ = color_agreement(f.rgb, f.depth, f.K, f.c2w, others, max_depth_diff=COVERAGE_DEPTH_TOL, blur_px=0)
        out.append({"seen": seen, "unseen": f.valid & ~seen, "no_depth": ~f.valid})
    return out


class _Pooled:
    """Errors pooled per coverage class over frames -> PSNR, pixel shares and (where there is measured depth) the
    depth MAE / p95 of the mean-depth render."""

    def __init__(self):
        self.se = dict.fromkeys(COVERAGE_CLASSES, 0.0)
        self.n = dict.fromkeys(COVERAGE_CLASSES, 0)
        self.dz = {k: [] for k in COVERAGE_CLASSES}

    def add(self, rgb: np.ndarray, gt: np.ndarray, masks: dict, depth: np.ndarray, depth_gt: np.ndarray) -> None:
        """``rgb``, ``gt`` [H, W, 3] in [0, 1]; ``depth``, ``depth_gt`` [H, W] z-depth (m; 0 = none measured)."""
        e = ((np.clip(rgb, 0, 1).astype(np.float64) - gt) ** 2).mean(-1)
        for k in COVERAGE_CLASSES:
            self.se[k] += float(e[masks[k]].sum())
            self.n[k] += int(masks[k].sum())
            m = masks[k] & (depth_gt > 0)
            self.dz[k].append(np.abs(depth[m] - depth_gt[m]))

    def result(self) -> dict:
        total = max(1, sum(self.n.values()))
        out = {}
        for k in COVERAGE_CLASSES:
            out[k] = {"share": self.n[k] / total,
                      "psnr": -10.0 * math.log10(max(self.se[k] / self.n[k], 1e-12)) if self.n[k] else float("nan")}
            dz = np.concatenate(self.dz[k]) if self.dz[k] else np.zeros(0)
            if dz.size:
                out[k].update(depth_mae_m=float(dz.mean()), depth_p95_m=float(np.quantile(dz, 0.95)))
        return out


def align_poses(model, grid, fcfg, frames, c2w_M44: np.ndarray, *, steps: int, rays: int = 4096,
                lr: float = 1e-3, seed: int = 0, progress: bool = True) -> tuple[np.ndarray, dict]:
    """Align held-out cameras to a frozen field by their images (test-time photometric pose optimisation).

    Each frame ``m`` gets an SE(3) correction (:class:`fastunc.frame_corrections.FramePoseCorrection`, uncentred: rotation
    about the camera centre, world translation) and an affine colour transform
    (:class:`fastunc.frame_corrections.FrameColorAffine`, uncentred, so exposure does not pull the pose); both are fitted by
    Adam to the squared colour error of random rays over all frames (``rays`` per step, marched as a render:
    ``render_step``, no depth guide), the poses at ``lr`` and the colours at ten times it, cosine-decayed to a
    tenth.  The field, its occupancy grid and the fit's own cameras do not change.

    Args:
        frames: M held-out frames (their images and intrinsics; their poses are ignored).
        c2w_M44: [M, 4, 4] starting camera-to-world poses in the field's world.

    Returns:
        the aligned poses [M, 4, 4] (float64) and how far they moved
        (``mean_cm``, ``max_cm``, ``mean_deg``, ``max_deg``, ``seconds``, ``loss_first``, ``loss_last``).
    """
    data = RayData(frames)
    data.c2w = torch.as_tensor(np.asarray(c2w_M44), dtype=torch.float32)
    poses, colour = FramePoseCorrection(len(frames), centred=False), FrameColorAffine(len(frames), centred=False)
    opt = torch.optim.Adam([{"params": list(poses.parameters()), "lr": lr, "base_lr": lr},
                            {"params": list(colour.parameters()), "lr": 10 * lr, "base_lr": 10 * lr}],
                           betas=(0.9, 0.99))
    march = fcfg.march.for_render()
    was = [p.requires_grad for p in model.parameters()]
    model.requires_grad_(False)  # frozen: the encoding then skips its table gradient
    losses, t0 = [], time.perf_counter()
    try:
        gen = torch.Generator().manual_seed(seed)
        for it in progress_bar(range(steps), desc="align poses", unit="it", disable=not progress):
            f = 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * it / max(1, steps)))
            for g in opt.param_groups:
                g["lr"] = g["base_lr"] * f
            o, d, rgb_gt, _, img = data.batch(rays, gen)
            o, d = poses(o, d, img)
            out = render_rays(model, grid, o, d, march, jitter=torch.rand(rays, generator=gen) * 0.999,
                              backend=fcfg.backend)
            loss = ((colour(out.color, img) - rgb_gt) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
    finally:
        for p, w in zip(model.parameters(), was):
            p.requires_grad_(w)
    aligned = poses.refined(torch.as_tensor(np.asarray(c2w_M44), dtype=torch.float64)).numpy()
    n = max(1, min(20, steps // 10))
    moved = {**poses.moved(), "seconds": time.perf_counter() - t0,
             "loss_first": float(np.mean(losses[:n])) if losses else float("nan"),
             "loss_last": float(np.mean(losses[-n:])) if losses else float("nan")}
    return aligned, moved


def evaluate(cfg: EvalConfig, progress: bool = True) -> dict:
    """Evaluate a fit run on a held-out split; writes JSON, a sparsification plot and a preview of the first frame.

    By default they are ``RUN/eval/eval_<split>.json``, ``sparsification_<split>.png`` and
    ``<split>_first_frame.png``; with ``cfg.json`` = ``DIR/NAME.json`` they are that file,
    ``DIR/NAME_sparsification.png`` (and .pdf) and ``DIR/NAME_first_frame.png`` (so an evaluation written elsewhere
    leaves the run's own pictures alone). The result dict names all three.
    """
    json_path, sparsification_png, first_png = _outputs(cfg)  # a bad --json fails before any work
    model, grid, fcfg, ck = load_run(cfg.run)
    frames = load_spaced(fcfg.scene, cfg.split, cfg.max_frames, downscale=fcfg.downscale)  # only those are read
    scene_c2w = np.stack([f.c2w for f in frames])
    field_c2w = transfer_to_world(fcfg, ck, scene_c2w, "field")  # None: one world
    app = nearest_appearance(fcfg, ck, scene_c2w, "scene") if cfg.appearance == "nearest" else None
    masks = pooled = None
    if cfg.coverage:
        train = load_scene(fcfg.scene, downscale=fcfg.downscale, names=list(ck["train_frames"])).frames
        masks, pooled = coverage_masks(frames, train), _Pooled()
    rng = np.random.default_rng(cfg.seed)
    per = {k: [] for k in ("psnr", "psnr_neutral", "psnr_affine", "ause_color", "ause_color_random", "ause_depth", "ause_depth_random")}
    curves = {k: [] for k in ("color", "color_oracle", "depth", "depth_oracle")}
    pool = {k: [] for k in ("ce", "cv", "de", "dv")}
    abs_err, abs_err_med = [], []
    t0 = time.perf_counter()
    for i, f in enumerate(progress_bar(frames, desc=f"eval {cfg.split}", unit="frame", disable=not progress)):
        H, W = f.hw
        c2w = f.c2w if field_c2w is None else field_c2w[i]
        r = render_image(model, grid, fcfg.march, f.K, c2w, H, W, backend=fcfg.backend)
        gt = f.rgb.astype(np.float32) / 255.0
        per["psnr_neutral"].append(psnr(np.clip(r["rgb"], 0, 1), gt))
        per["psnr_affine"].append(affine_psnr(np.clip(r["rgb"], 0, 1), gt))
        r["rgb"] = _coloured(r["rgb"], app, i)  # the colour errors below, the headline PSNR and the preview are of it
        per["psnr"].append(psnr(np.clip(r["rgb"], 0, 1), gt))
        if pooled is not None:
            pooled.add(r["rgb"], gt, masks[i], r["depth"], f.depth)
        ce = ((r["rgb"] - gt) ** 2).mean(-1).ravel()
        cv = r["color_var"].ravel()
        a = ause(ce, cv, cfg.ause_steps)
        per["ause_color"].append(a["ause"])
        per["ause_color_random"].append(ause(ce, rng.random(ce.size), cfg.ause_steps)["ause"])
        curves["color"].append(a["curve"])
        curves["color_oracle"].append(a["oracle"])
        valid = f.valid.ravel()
        de = ((r["depth"].ravel() - f.depth.ravel()) ** 2)[valid]
        dv = r["depth_var"].ravel()[valid]
        abs_err.append(np.sqrt(de))
        abs_err_med.append(np.abs(r["depth_median"].ravel() - f.depth.ravel())[valid])
        if de.size:
            a = ause(de, dv, cfg.ause_steps)
            per["ause_depth"].append(a["ause"])
            per["ause_depth_random"].append(ause(de, rng.random(de.size), cfg.ause_steps)["ause"])
            curves["depth"].append(a["curve"])
            curves["depth_oracle"].append(a["oracle"])
        sub = rng.random(ce.size) < min(1.0, 20000 / ce.size)
        pool["ce"].append(ce[sub]); pool["cv"].append(cv[sub])
        subd = rng.random(de.size) < min(1.0, 20000 / max(de.size, 1))
        pool["de"].append(de[subd]); pool["dv"].append(dv[subd])
        if i == 0:
            d = f.depth[f.valid]
            atomic_write_png(first_png,
                             preview_panel(r, f, (float(d.min()), float(d.max())) if d.size else (0.0, 5.0)))
    seconds = time.perf_counter() - t0
    aligned = None
    if cfg.align_steps:
        start = scene_c2w if field_c2w is None else field_c2w
        c2w_al, moved = align_poses(model, grid, fcfg, frames, start, steps=cfg.align_steps, rays=cfg.align_rays,
                                    lr=cfg.align_lr, seed=cfg.seed, progress=progress)
        al = {"psnr": [], "psnr_affine": [], "err": []}
        al_pooled = _Pooled() if masks is not None else None
        for i, f in enumerate(frames):
            r = render_image(model, grid, fcfg.march, f.K, c2w_al[i], *f.hw, backend=fcfg.backend)
            gt = f.rgb.astype(np.float32) / 255.0
            al["psnr_affine"].append(affine_psnr(np.clip(r["rgb"], 0, 1), gt))
            rgb = _coloured(r["rgb"], app, i)
            al["psnr"].append(psnr(np.clip(rgb, 0, 1), gt))
            if al_pooled is not None:
                al_pooled.add(rgb, gt, masks[i], r["depth"], f.depth)
            al["err"].append(np.abs(r["depth"] - f.depth)[f.valid])
        aligned = {"steps": cfg.align_steps, "rays": cfg.align_rays, "lr": cfg.align_lr,
                   "psnr": float(np.mean(al["psnr"])), "psnr_affine": float(np.mean(al["psnr_affine"])),
                   **_abs_stats(np.concatenate(al["err"]), "depth"), "moved": moved,
                   "per_frame_psnr": [float(x) for x in al["psnr"]],
                   **({"coverage": al_pooled.result()} if al_pooled is not None else {})}
    abs_all = np.concatenate(abs_err)
    res = {
        "run": str(cfg.run), "split": cfg.split, "n_frames": len(frames),
        "psnr": float(np.mean(per["psnr"])),
        "psnr_neutral": float(np.mean(per["psnr_neutral"])),
        "psnr_affine": float(np.mean(per["psnr_affine"])),
        "appearance": "nearest" if app is not None else "neutral",
        # the tail: a mean far above the median means a few pixels (edges, floaters, holes) carry the MAE
        **_abs_stats(abs_all, "depth"),
        # the same errors of the median-depth render (unerf.render_image's depth_median)
        **_abs_stats(np.concatenate(abs_err_med), "median_depth"),
        **{k: float(np.mean(v)) if v else float("nan") for k, v in per.items() if not k.startswith("psnr")},
        "spearman_color": spearman(np.concatenate(pool["cv"]), np.concatenate(pool["ce"])),
        "spearman_depth": spearman(np.concatenate(pool["dv"]), np.concatenate(pool["de"])),
        "poses_to_field_world": field_c2w is not None,
        "train_seconds": float(ck.get("train_seconds", float("nan"))),
        "eval_seconds": seconds,
        "per_frame_psnr": [float(x) for x in per["psnr"]],
        "frames": [f.name for f in frames],
        **_nearest_training_camera(fcfg, ck, scene_c2w),
        **({"coverage": pooled.result()} if pooled is not None else {}),
        **({"aligned": aligned} if aligned is not None else {}),
    }
    fr = np.arange(cfg.ause_steps) / cfg.ause_steps
    panels = {f"{kind} sparsification, AUSE {res[f'ause_{kind}']:.3f} (random {res[f'ause_{kind}_random']:.3f})":
              {"by predicted variance": np.mean(curves[kind], 0),
               "oracle (true error)": np.mean(curves[f"{kind}_oracle"], 0), "random": np.ones_like(fr)}
              for kind in ("color", "depth") if curves[kind]}
    if panels:
        plot_sparsification(sparsification_png, fr, panels)
        res["sparsification_png"] = str(sparsification_png)
    res["first_frame_png"] = str(first_png)
    atomic_write_json(json_path, res)
    res["json"] = str(json_path)
    return res


def _outputs(cfg: EvalConfig) -> tuple[Path, Path, Path]:
    """``(JSON, sparsification plot, first-frame preview)`` paths of an evaluation (see :func:`evaluate`)."""
    if not cfg.json:
        out = Path(cfg.run) / "eval"
        return out / f"eval_{cfg.split}.json", out / f"sparsification_{cfg.split}.png", out / f"{cfg.split}_first_frame.png"
    j = Path(cfg.json)
    if j.suffix != ".json":
        raise ValueError(f"--json {j}: expected a path ending in .json")
    return j, j.with_name(f"{j.stem}_sparsification.png"), j.with_name(f"{j.stem}_first_frame.png")


def _coloured(rgb: np.ndarray, app, i: int) -> np.ndarray:
    """Render colour [H, W, 3] of held-out frame ``i`` in its nearest training cameras' appearance (``app``, from
    :func:`fastunc.frame_corrections.nearest_appearance`; ``None`` = neutral: unchanged)."""
    return rgb if app is None else rgb @ app[0][i].T + app[1][i]


def _nearest_training_camera(fcfg, ck, c2w_M44: np.ndarray) -> dict:
    """Per held-out camera [M, 4, 4] (scene poses), the nearest training camera's (:func:`fastunc.poses.nearest_poses`)
    centre distance (cm) and optical-axis angle (degrees): how far each view is from what the field was fitted to."""
    from .poses import nearest_poses, pose_distances

    _, own, _ = train_cameras(fcfg, ck)
    cm, deg = [], []
    for c in np.asarray(c2w_M44):
        j = nearest_poses(own, c, 1)[0]
        dist, ang = pose_distances(own[j : j + 1], c)
        cm.append(float(100 * dist[0]))
        deg.append(float(ang[0]))
    return {"per_frame_nearest_train_cm": cm, "per_frame_nearest_train_deg": deg}


def _abs_stats(err: np.ndarray, prefix: str) -> dict:
    """MAE, RMSE, median and 95th percentile (m) of absolute depth errors [N], keyed ``{prefix}_mae_m`` ..."""
    keys = [f"{prefix}_{k}_m" for k in ("mae", "rmse", "median", "p95")]
    if not err.size:
        return dict.fromkeys(keys, float("nan"))
    vals = (err.mean(), np.sqrt((err ** 2).mean()), np.median(err), np.quantile(err, 0.95))
    return {k: float(v) for k, v in zip(keys, vals)}


def _cli(args) -> int:
    res = evaluate(EvalConfig(run=args.run, split=args.split, max_frames=args.max_frames, json=args.json,
                              appearance=args.appearance, align_steps=args.align_steps,
                              coverage=args.coverage))
    colour = (f" (nearest training cameras' colour; neutral {res['psnr_neutral']:.2f} dB)"
              if res["appearance"] == "nearest" else "")
    print(f"eval {res['split']} ({res['n_frames']} frames): PSNR {res['psnr']:.2f} dB{colour}, "
          f"{res['psnr_affine']:.2f} dB after a per-image affine colour fit; depth MAE "
          f"{100 * res['depth_mae_m']:.2f} cm (median {100 * res['depth_median_m']:.2f}, 95th percentile "
          f"{100 * res['depth_p95_m']:.2f}), RMSE {100 * res['depth_rmse_m']:.2f} cm; median-depth render MAE "
          f"{100 * res['median_depth_mae_m']:.2f} cm (95th percentile {100 * res['median_depth_p95_m']:.2f})")
    print(f"  AUSE color {res['ause_color']:.3f} (random {res['ause_color_random']:.3f}), "
          f"depth {res['ause_depth']:.3f} (random {res['ause_depth_random']:.3f}); Spearman color "
          f"{res['spearman_color']:.2f}, depth {res['spearman_depth']:.2f} -> {res['json']}")
    if "coverage" in res:
        print("  PSNR by what the training frames saw (pooled): " + ", ".join(
            f"{k.replace('_', ' ')} {v['psnr']:.2f} dB ({100 * v['share']:.0f} % of pixels"
            + (f"; depth MAE {100 * v['depth_mae_m']:.2f} cm, p95 {100 * v['depth_p95_m']:.1f})" if "depth_mae_m" in v else ")")
            for k, v in res["coverage"].items()))
    if "aligned" in res:
        a, m = res["aligned"], res["aligned"]["moved"]
        print(f"  held-out cameras aligned to the field ({a['steps']} steps, {m['seconds']:.0f} s; moved "
              f"{m['mean_cm']:.2f} cm / {m['mean_deg']:.2f}° on average, max {m['max_cm']:.2f} cm / {m['max_deg']:.2f}°): "
              f"PSNR {a['psnr']:.2f} dB, {a['psnr_affine']:.2f} dB after the affine fit; depth MAE "
              f"{100 * a['depth_mae_m']:.2f} cm (95th percentile {100 * a['depth_p95_m']:.2f}) - an oracle (it uses "
              "the held-out images), not a score")
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("eval", help="held-out PSNR, depth error and uncertainty quality (AUSE) of a fit run")
    p.add_argument("run", help="fit run folder")
    p.add_argument("--split", default="test", help="held-out split (default test)")
    p.add_argument("--max-frames", type=int, default=50, help="evenly spaced subset (0 = all; default 50)")
    p.add_argument("--json", help="output JSON (default RUN/eval/eval_<split>.json); the plot and the first frame's "
                   "preview go beside it as NAME_sparsification.png and NAME_first_frame.png")
    p.add_argument("--appearance", choices=APPEARANCES, default="nearest",
                   help="a fit with per-frame colour transforms: colour each frame by the mean transform of its "
                   "nearest training cameras (default) or render the neutral colour (the identity); both are reported")
    p.add_argument("--align-steps", type=int, default=0,
                   help="also align each held-out camera to the frozen field by its own image for N steps (BARF's "
                   "test-time pose optimisation) and report the scores there: an oracle telling the held-out "
                   "frames' pose error from the field's (0 = off, the default; 300 is a start)")
    p.add_argument("--coverage", action="store_true",
                   help="also split the PSNR by pixels whose measured surface some training frame saw, none saw, "
                   "or that have no measured depth (reads the run's training frames)")
    p.set_defaults(func=_cli)
