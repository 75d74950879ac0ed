"""E-SCRNet's training data (paper, Sec. III-B): frames, their scene-coordinate targets, rendered views
with their masks and κ weights, and the samples and batch order a training step draws.

Targets are scene coordinates back-projected from depth and pose (:func:`fastunc.geometry.backproject`),
relative to the scene centre (m), sampled at the output cells' pixels (stride :data:`STRIDE`). Real
frames weigh 1; rendered views (the render stage's output, or the views ``fastunc select`` chose from
one) are masked where the U-NeRF colour/depth variance is over a threshold and otherwise weighted by
``κ = exp(−2 (σ²_c + σ²_z))``. Used by the trainer (:mod:`fastunc.scr_train`), the localizer
(:mod:`fastunc.localize`) and the view selection (:mod:`fastunc.select`).

The settings read here (``cfg``) are a :class:`fastunc.scr_train.TrainConfig`'s fields (or anything
with them): the view masks' ``max_color_var``, ``max_depth_var``, ``min_opacity``, ``tsdf_agree_m``,
``view_color_tol``, ``view_color_frames``, and the augmentation's ``crop`` and ``aug_*``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from .evidential import kappa_from_variance
from .geometry import backproject, color_agreement
from .io import read_json
from .poses import nearest_poses
from .scene import downscale_frame, evenly_spaced, load_scene, split_names
from .scr_net import SCRNet

__all__ = ["STRIDE", "ViewTargets", "crop_hw", "frame_targets", "load_frames", "heldout_names", "heldout_frames",
           "load_render_views", "nearest_frames",
           "extra_source", "SCRDataset", "BatchOrder"]

log = logging.getLogger(__name__)

#: Pixels per output cell of the net: targets and predictions live on this grid.
STRIDE = SCRNet.OUTPUT_STRIDE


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


def crop_hw(H: int, W: int) -> tuple[int, int]:
    """``(H, W)`` cropped down to a multiple of :data:`STRIDE` (the top-left part is kept)."""
    return H - H % STRIDE, W - W % STRIDE


def frame_targets(frame, center: np.ndarray, weight: np.ndarray | None = None) -> ViewTargets:
    """Full-resolution targets of a frame (``frame.rgb``, ``.depth``, ``.K``, ``.c2w``, ``.name``).

    Args:
        frame: a :class:`fastunc.scene.Frame` (or anything with those attributes).
        center: [3] scene centre (world, m) subtracted from the coordinates.
        weight: [H, W] per-pixel κ (0 = ignore); ``None``: 1 where the depth is valid.
    """
    H, W = crop_hw(*frame.depth.shape)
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


def heldout_names(scene: str | Path, split: str, every: int, n: int) -> list[str]:
    """Names of ``n`` frames of ``split`` that the few-view setting (every ``every``-th frame, starting with
    the first) leaves out, evenly spaced among them ([] with ``every = 1`` or ``n = 0``).  No training
    ever sees them: the trainer's validation frames and, with the test split, never a query of it."""
    names = split_names(scene, split)
    used = set(names[::int(every)])
    held = [x for x in names if x not in used]
    return [held[i] for i in evenly_spaced(len(held), n)] if held and n > 0 else []


def heldout_frames(scene: str | Path, split: str, every: int, n: int, downscale: int) -> list:
    """The frames of :func:`heldout_names` (:class:`fastunc.scene.Frame`, at ``downscale``)."""
    names = heldout_names(scene, split, every, n)
    return load_scene(scene, downscale=downscale, names=names).frames if names else []


def load_render_views(render_dir: str | Path, center: np.ndarray, cfg,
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

    def __init__(self, views: list[ViewTargets], cfg):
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


class BatchOrder:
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
