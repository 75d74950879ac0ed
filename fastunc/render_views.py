"""``fastunc render RUN``: RGB-D views with per-pixel colour and depth uncertainty (paper Sec. III).

``fastunc render RUN --candidates poses.txt`` renders the poses of a ``poses.txt`` file (e.g. from
``fastunc candidates``); ``fastunc render RUN --split test`` renders the frames of a split of the
run's own scene (for inspection: PSNR and depth error against the real images are added).

Camera.  The base camera is the run's training camera (``K`` and ``H x W`` stored in the
checkpoint; in ``--split`` mode each frame's own).  ``--intrinsics FILE`` (a 3x3 matrix file)
replaces ``K`` as given; ``--width W --height H`` set the image size, and without ``--intrinsics``
rescale ``K`` to keep the field of view (``fx, cx`` by ``W / W0``, ``fy, cy`` by ``H / H0``).
``--downscale D`` then divides ``K`` and the size by ``D`` (relative to the run's training
resolution; in ``--split`` mode the frames are loaded at ``fit downscale * D``).

Output folder (default ``RUN/render/<poses file stem>`` or ``RUN/render/split-<split>``) is a
frames-layout scene that :func:`fastunc.scene.load_scene` reads (SCR training takes it as extra
data, ``fastunc scr train --extra``)::

    camera-intrinsics.txt          3x3 K of every view
    split_all.txt                  the complete views, one name a line
    frames/frame-XXXXXX.depth.png  uint16 z-depth in mm; 0 where opacity < opacity_threshold
    frames/frame-XXXXXX.pose.txt   4x4 camera-to-world (OpenCV axes x right, y down, z forward; m),
                                   in the scene's world (see "Refined cameras")
    frames/frame-XXXXXX.unc.npz    float32 [H, W]: depth (z-depth, m; Sum w t dz, not masked),
                                   color_var (isotropic, per channel), depth_var (m^2 of the
                                   z-depth), opacity (Sum w)
    frames/frame-XXXXXX.color.png  RGB uint8 (written last: it makes the view exist)
    previews/frame-XXXXXX.png      RGB | depth (turbo, one near/far for all views) | colour sigma |
                                   depth sigma | opacity (inferno, fixed ranges) [| real RGB, depth]
    summary.csv, summary.json      one row per view (below); summary.json also the aggregate
    render.json                    what was rendered (run, iteration, camera, poses, settings)

``XXXXXX`` is the view's position in the poses file (or split); the row's ``pose_id`` is the name
from the poses file (or the scene's frame name).  Summary columns, over the pixels with
``opacity >= opacity_threshold`` ("opaque", NaN if none): ``color_var_mean``, ``color_var_p90``,
``depth_var_mean``, ``depth_var_p90``, ``depth_min``, ``depth_median``; ``opaque_fraction`` over
all pixels; ``out_of_bounds`` (camera centre outside the run's AABB: rendered, but flagged); in
``--split`` mode also ``psnr`` (of the written 8-bit RGB) and ``depth_mae`` (m, valid real depth).

Refined cameras.  A fit with ``pose_refine`` has its own world: its training cameras moved by a
few cm that vary along the capture.  Candidates (``fastunc candidates`` takes the refined cameras)
are rendered as posed, in the field's world, and each view's ``pose.txt`` is moved into the scene's
world by the correction of its nearest training camera (:func:`fastunc.poses.transfer_poses`), so
that E-SCRNet, whose scene coordinates and TSDF use the scene's poses, sees the rendered colour
where the scene has it.  ``--split`` views are the scene's own poses: they are rendered where the
field has them (the reverse move) and written as they are.

Colour.  A fit with per-frame colour transforms (``appearance = "affine"``) renders the neutral colour
by default (``appearance = "neutral"``: the field itself; what the pipeline's views are measured with);
``appearance = "nearest"`` colours each view by the mean transform of its nearest training cameras
(:func:`fastunc.frame_corrections.nearest_appearance`): the exposure and white balance the capture had there.  Only
``color.png`` changes; the colour variance is left as rendered (as in training).

Resuming.  Each file is written atomically and a view's ``color.png`` last, so a view is complete
iff its ``color.png`` exists; re-running skips complete views (their summary rows are recomputed
from the written files, so the tables are the same).  ``render.json`` records the camera, poses,
checkpoint iteration and march settings; re-running into a folder made with different ones is an
error unless ``force`` (which re-renders everything and removes views beyond the new list).

Bad input.  A malformed poses file raises ValueError with ``file:line`` before anything is
written; a missing or incompatible run folder raises FileNotFoundError / ValueError naming it.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .candidates import in_bounds
from .geometry import check_intrinsics, scale_intrinsics
from .io import atomic_save_npz, atomic_write_json, atomic_write_png, atomic_write_text, read_json, remove_stale_temps
from .poses import read_pose_matrix, read_matrix, read_poses
from .progress import progress_bar
from .scene import SEVEN_SCENES_HW, Frame, load_scene, read_rgb
from .scene_layouts import SEVEN_SCENES_DEPTH_K
from .threads import torch_threads
from .unerf import MarchConfig, render_image
from .viz import colorize, hstack_panels

log = logging.getLogger(__name__)

__all__ = ["RenderConfig", "render_views", "view_stats", "depth_to_png_mm", "UNC_KEYS", "SUMMARY_COLUMNS"]

UNC_KEYS = ("depth", "color_var", "depth_var", "opacity")  # arrays of frame-XXXXXX.unc.npz (float32 [H, W])
SUMMARY_COLUMNS = ("index", "frame", "pose_id", "color_var_mean", "color_var_p90", "depth_var_mean",
                   "depth_var_p90", "depth_min", "depth_median", "opaque_fraction", "out_of_bounds")
MANIFEST = "render.json"
APPEARANCES = ("neutral", "nearest")  # RenderConfig.appearance
MM_PER_M = 1000.0
U16_MAX_VALID = 65534  # 65535 is read as invalid


@dataclass
class RenderConfig:
    """What ``fastunc render`` renders and how (module docstring)."""

    run: str  # fit run folder
    candidates: str | None = None  # poses file to render (exclusive with split)
    split: str | None = None  # or: a split of the run's scene (e.g. "test")
    out: str | None = None  # output folder (default RUN/render/<poses stem> or RUN/render/split-<split>)
    downscale: int = 1  # divides K and the image size (relative to the run's training resolution)
    width: int | None = None  # image width (with height); K rescaled unless intrinsics is given
    height: int | None = None  # image height
    intrinsics: str | None = None  # 3x3 intrinsics file replacing the run's K
    opacity_threshold: float = 0.5  # depth PNG is 0 and summary statistics skip pixels under this opacity
    depth_range: tuple[float, float] | None = None  # preview near/far (m); None: (0, half the AABB diagonal)
    color_sigma_max: float = 0.3  # preview range of the colour sigma (sqrt color_var)
    depth_sigma_max: float = 0.3  # preview range of the depth sigma (m)
    march: MarchConfig | None = None  # ray marching (None: the run's own settings)
    chunk: int = 1 << 15  # rays per render batch
    force: bool = False  # re-render complete views (and accept a folder made with other settings)
    previews: bool = True  # write previews/
    appearance: str = "neutral"  # "neutral" or "nearest" (module docstring, "Colour")

    def validate(self) -> "RenderConfig":
        if (self.candidates is None) == (self.split is None):
            raise ValueError("render: give exactly one of candidates (a poses file) or split")
        if int(self.downscale) != self.downscale or self.downscale < 1:
            raise ValueError(f"downscale must be a positive integer, got {self.downscale}")
        if (self.width is None) != (self.height is None):
            raise ValueError("render: give --width and --height together")
        if self.width is not None and (self.width < 1 or self.height < 1):
            raise ValueError(f"width and height must be >= 1, got {self.width}x{self.height}")
        if self.split is not None and (self.width is not None or self.intrinsics is not None):
            raise ValueError("render --split uses the frames' own cameras: --width/--height/--intrinsics "
                             "apply to --candidates only")
        if not 0.0 <= self.opacity_threshold <= 1.0:
            raise ValueError(f"opacity_threshold must be in [0, 1], got {self.opacity_threshold}")
        if self.depth_range is not None and not (0 <= self.depth_range[0] < self.depth_range[1]):
            raise ValueError(f"depth_range must be (near, far) with 0 <= near < far, got {self.depth_range}")
        if self.chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {self.chunk}")
        if self.appearance not in APPEARANCES:
            raise ValueError(f"render: appearance must be one of {APPEARANCES}, got {self.appearance!r}")
        return self


@dataclass
class _View:
    pose_id: str  # name in the poses file / scene frame name
    c2w: np.ndarray  # [4, 4] camera-to-world
    K: np.ndarray  # [3, 3]
    hw: tuple[int, int]
    gt: Frame | None = None  # real frame (split mode)
    scene_c2w: np.ndarray | None = None  # [4, 4] the pose in the scene's world, written to pose.txt; None = c2w
    color_Ab: tuple[np.ndarray, np.ndarray] | None = None  # colour transform (A [3, 3], b [3]); None = neutral

    @property
    def written_c2w(self) -> np.ndarray:
        return self.c2w if self.scene_c2w is None else self.scene_c2w


# --------------------------------------------------------------------------------------------
# per-view arrays and statistics


def depth_to_png_mm(depth: np.ndarray, opacity: np.ndarray, opacity_threshold: float) -> np.ndarray:
    """[H, W] z-depth (m) -> uint16 millimetres, 0 where ``opacity < opacity_threshold``, the depth is
    not finite or not positive; clipped to 65534 mm (65535 reads as invalid)."""
    mm = np.rint(np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0) * MM_PER_M)
    ok = (opacity >= opacity_threshold) & np.isfinite(depth) & (mm > 0)
    return np.where(ok, np.clip(mm, 0, U16_MAX_VALID), 0).astype(np.uint16)


def _mean_p90(x: np.ndarray) -> tuple[float, float]:
    return (float(x.mean()), float(np.percentile(x, 90))) if x.size else (math.nan, math.nan)


def view_stats(unc: dict, opacity_threshold: float) -> dict:
    """Summary statistics of one view's uncertainty arrays (``UNC_KEYS``, [H, W]) over its opaque
    pixels (``opacity >= opacity_threshold``; NaN if there are none)."""
    opaque = unc["opacity"] >= opacity_threshold
    cv_mean, cv_p90 = _mean_p90(unc["color_var"][opaque])
    dv_mean, dv_p90 = _mean_p90(unc["depth_var"][opaque])
    d = unc["depth"][opaque]
    return {"color_var_mean": cv_mean, "color_var_p90": cv_p90, "depth_var_mean": dv_mean, "depth_var_p90": dv_p90,
            "depth_min": float(d.min()) if d.size else math.nan,
            "depth_median": float(np.median(d)) if d.size else math.nan,
            "opaque_fraction": float(opaque.mean())}


def _matrix_text(c2w: np.ndarray) -> str:
    """A 4x4 matrix as text, shortest floats that read back exactly (7-Scenes ``pose.txt`` layout)."""
    return "".join(" ".join(repr(float(x)) for x in row) + "\n" for row in np.asarray(c2w, np.float64))


def _preview(r: dict, rgb8: np.ndarray, gt: Frame | None, cfg: RenderConfig, depth_range) -> np.ndarray:
    lo, hi = depth_range
    panels = [("render", rgb8),
              ("depth", colorize(r["depth"], "turbo", lo, hi, invalid=r["opacity"] < cfg.opacity_threshold)),
              ("color sigma", colorize(np.sqrt(np.maximum(r["color_var"], 0)), "inferno", 0.0, cfg.color_sigma_max)),
              ("depth sigma", colorize(np.sqrt(np.maximum(r["depth_var"], 0)), "inferno", 0.0, cfg.depth_sigma_max)),
              ("opacity", colorize(r["opacity"], "inferno", 0.0, 1.0))]
    if gt is not None:
        panels += [("real", gt.rgb), ("real depth", colorize(gt.depth, "turbo", lo, hi, invalid=~gt.valid))]
    return hstack_panels(panels, cols=len(panels) if gt is None else 4)


# --------------------------------------------------------------------------------------------
# planning: everything is validated before anything is written


def _base_camera(cfg: RenderConfig, ck: dict, run: Path) -> tuple[np.ndarray, tuple[int, int]]:
    for key in ("image_hw", "K"):
        if key not in ck:
            raise ValueError(f"{run}: checkpoint lacks {key!r} (made by an older fastunc fit); refit the run")
    K = check_intrinsics(ck["K"], what=f"{run} checkpoint K")
    H, W = (int(x) for x in ck["image_hw"])
    if cfg.intrinsics is not None:
        K = check_intrinsics(read_matrix(cfg.intrinsics, (3, 3), what="intrinsics"), what=cfg.intrinsics)
        if cfg.width is not None:
            H, W = cfg.height, cfg.width
    elif cfg.width is not None:
        K = K.copy()
        K[0] *= cfg.width / W
        K[1] *= cfg.height / H
        H, W = cfg.height, cfg.width
    if cfg.downscale > 1:
        K, H, W = scale_intrinsics(K, 1.0 / cfg.downscale), H // cfg.downscale, W // cfg.downscale
        if H < 1 or W < 1:
            raise ValueError(f"downscale {cfg.downscale} leaves no pixels")
    return K, (H, W)


def _plan(cfg: RenderConfig):
    """Validate the inputs and list the views: ``(model, grid, fit config, checkpoint, views, source)``."""
    from .fit import load_run
    from .frame_corrections import nearest_appearance, transfer_to_world

    cfg.validate()
    names = poses = None
    if cfg.candidates is not None:
        names, poses = read_poses(cfg.candidates)  # file:line errors before anything else happens
    run = Path(cfg.run)
    model, grid, fcfg, ck = load_run(run)
    if cfg.candidates is not None:
        K, hw = _base_camera(cfg, ck, run)
        scene_c2w = transfer_to_world(fcfg, ck, poses, "scene")
        views = [_View(n, T, K, hw, scene_c2w=None if scene_c2w is None else scene_c2w[i])
                 for i, (n, T) in enumerate(zip(names, poses))]
        source = {"candidates": str(Path(cfg.candidates).resolve())}
    else:
        scene = load_scene(fcfg.scene, downscale=fcfg.downscale * cfg.downscale, split=cfg.split)
        frames = scene.frames_of(cfg.split) if cfg.split in scene.splits else scene.frames
        field_c2w = transfer_to_world(fcfg, ck, np.stack([f.c2w for f in frames]), "field")
        views = [_View(f.name, f.c2w if field_c2w is None else field_c2w[i], f.K, f.hw, f,
                       scene_c2w=None if field_c2w is None else f.c2w) for i, f in enumerate(frames)]
        source = {"split": cfg.split, "scene": str(fcfg.scene)}
    app = nearest_appearance(fcfg, ck, np.stack([v.c2w for v in views]), "field") if cfg.appearance == "nearest" else None
    if app is None and cfg.appearance == "nearest":
        log.warning("render: %s learned no per-frame colour (appearance none): --appearance nearest renders "
                    "the neutral colour", run)
    for i, v in enumerate(views if app is not None else ()):
        v.color_Ab = (app[0][i], app[1][i])
    Ks = {tuple(np.round(v.K, 9).reshape(-1)) for v in views}
    if len(Ks) != 1 or len({v.hw for v in views}) != 1:
        raise ValueError(f"render: views need one camera for the frames layout; got {len(Ks)} intrinsics "
                         f"and sizes {sorted({v.hw for v in views})}")
    v0 = views[0]
    if np.allclose(v0.K, SEVEN_SCENES_DEPTH_K) and v0.hw == SEVEN_SCENES_HW:
        log.warning("render: K and size are the 7-Scenes depth camera's; load_scene would apply its depth "
                    "registration to this folder (pass register_depth=False when loading it)")
    return model, grid, fcfg, ck, views, source


def _manifest(cfg: RenderConfig, fcfg, ck: dict, views: list[_View], source: dict, march: MarchConfig,
              depth_range) -> dict:
    h = hashlib.sha256()
    for v in views:
        h.update(v.pose_id.encode() + b"\0" + np.ascontiguousarray(v.c2w, np.float64).tobytes())
    return {"run": str(Path(cfg.run).resolve()), "iteration": int(ck["iteration"]), **source,
            "K": views[0].K.tolist(), "hw": list(views[0].hw), "n_views": len(views), "poses_sha256": h.hexdigest(),
            "march": asdict(march), "backend": fcfg.backend, "opacity_threshold": cfg.opacity_threshold,
            "depth_range": list(depth_range), "poses_to_scene_world": views[0].scene_c2w is not None,
            "appearance": "nearest" if views[0].color_Ab is not None else "neutral"}


_COMPARED = ("run", "iteration", "K", "hw", "n_views", "poses_sha256", "march", "opacity_threshold", "depth_range",
             "appearance")
_BEFORE = {"appearance": "neutral"}  # what a manifest written before a compared field existed had


def _check_folder(out: Path, manifest: dict, force: bool) -> None:
    """Refuse to resume into a folder rendered with other settings (unless ``force``)."""
    path = out / MANIFEST
    if not path.is_file():
        if (out / "frames").is_dir() and any((out / "frames").iterdir()) and not force:
            raise ValueError(f"{out}: has frames/ but no {MANIFEST}: not a fastunc render folder; "
                             "choose another --out")
        return
    old = read_json(path)
    diff = [k for k in _COMPARED if _json_norm(old.get(k, _BEFORE.get(k))) != _json_norm(manifest.get(k))]
    if diff and not force:
        raise ValueError(f"{out}: already holds a render with different {', '.join(diff)}; use another --out, "
                         "or --force to re-render it")


def _json_norm(x):
    """A value as it reads back from JSON (tuples -> lists), for manifest comparison."""
    return json.loads(json.dumps(x))


def _remove_stale(out: Path, n_views: int) -> None:
    """Remove files of views numbered ``>= n_views`` and the split file (``force`` re-render)."""
    (out / "split_all.txt").unlink(missing_ok=True)
    for d, pat in ((out / "frames", "frame-*.*"), (out / "previews", "frame-*.png")):
        for p in d.glob(pat) if d.is_dir() else []:
            try:
                idx = int(p.name.split(".")[0][len("frame-"):])
            except ValueError:
                continue
            if idx >= n_views:
                p.unlink()


# --------------------------------------------------------------------------------------------
# rendering


def _complete(fdir: Path, stem: str) -> bool:
    return all((fdir / f"{stem}.{s}").is_file() for s in ("depth.png", "pose.txt", "unc.npz", "color.png"))


def _render_one(model, grid, march, view: _View, fdir: Path, pdir: Path, stem: str, cfg: RenderConfig,
                depth_range, backend: str) -> tuple[dict, np.ndarray]:
    H, W = view.hw
    r = render_image(model, grid, march, view.K, view.c2w, H, W, chunk=cfg.chunk, backend=backend)
    if view.color_Ab is not None:
        r["rgb"] = r["rgb"] @ view.color_Ab[0].T + view.color_Ab[1]
    rgb8 = np.rint(np.clip(r["rgb"], 0.0, 1.0) * 255.0).astype(np.uint8)
    unc = {k: np.ascontiguousarray(r[k], dtype=np.float32) for k in UNC_KEYS}
    atomic_write_png(fdir / f"{stem}.depth.png", depth_to_png_mm(unc["depth"], unc["opacity"], cfg.opacity_threshold))
    atomic_write_text(fdir / f"{stem}.pose.txt", _matrix_text(view.written_c2w))
    atomic_save_npz(fdir / f"{stem}.unc.npz", **unc)
    if cfg.previews:
        atomic_write_png(pdir / f"{stem}.png", _preview(r, rgb8, view.gt, cfg, depth_range))
    atomic_write_png(fdir / f"{stem}.color.png", rgb8)  # last: the view now exists
    return unc, rgb8


def _read_view(fdir: Path, stem: str) -> tuple[dict, np.ndarray]:
    with np.load(fdir / f"{stem}.unc.npz") as z:
        unc = {k: np.asarray(z[k], np.float32) for k in UNC_KEYS}
    return unc, read_rgb(fdir / f"{stem}.color.png")


def render_views(cfg: RenderConfig, progress: bool = True) -> dict:
    """Render every view of ``cfg`` into its output folder (module docstring); returns the summary.

    Returns:
        ``{"out", "views": [row per view], "aggregate": {...}}``, as written to ``summary.json``.

    Raises:
        FileNotFoundError / ValueError: malformed poses file (``file:line``), missing or incompatible
            run folder, bad camera options, or an output folder holding a different render.
    """
    model, grid, fcfg, ck, views, source = _plan(cfg)
    march = cfg.march if cfg.march is not None else fcfg.march
    run = Path(cfg.run)
    if cfg.out is not None:
        out = Path(cfg.out)
    else:
        out = run / "render" / (Path(cfg.candidates).stem if cfg.candidates else f"split-{cfg.split}")
    aabb = grid.aabb.double().numpy()
    depth_range = cfg.depth_range or (0.0, 0.5 * float(np.linalg.norm(aabb[3:] - aabb[:3])))
    manifest = _manifest(cfg, fcfg, ck, views, source, march, depth_range)
    _check_folder(out, manifest, cfg.force)
    fdir, pdir = out / "frames", out / "previews"
    if cfg.force:
        _remove_stale(out, len(views))
    for d in (out, fdir, pdir):  # writes a kill cut short (a re-run continues with the views that are complete)
        remove_stale_temps(d)
    atomic_write_json(out / MANIFEST, {**manifest, "views": [v.pose_id for v in views]})
    atomic_write_text(out / "camera-intrinsics.txt", _matrix_text(views[0].K))
    from .kernels.runtime import init_taichi

    init_taichi()
    torch_threads()  # the MLPs on as many threads as the kernels, whatever ran before (a fixed count repeats)
    rows, n_rendered, seconds = [], 0, 0.0
    oob = ~in_bounds(np.stack([v.c2w[:3, 3] for v in views]), aabb)
    bar = progress_bar(views, desc=f"render {out.name}", unit="view", disable=not progress)
    for i, view in enumerate(bar):
        stem = f"frame-{i:06d}"
        if not cfg.force and _complete(fdir, stem) and np.allclose(read_pose_matrix(fdir / f"{stem}.pose.txt"),
                                                                   view.written_c2w, atol=1e-9):
            unc, rgb8 = _read_view(fdir, stem)
        else:
            t0 = time.perf_counter()
            unc, rgb8 = _render_one(model, grid, march, view, fdir, pdir, stem, cfg, depth_range, fcfg.backend)
            seconds += time.perf_counter() - t0
            n_rendered += 1
            bar.set_postfix(rays_s=f"{n_rendered * view.hw[0] * view.hw[1] / max(seconds, 1e-9) / 1e3:.1f}k")
        row = {"index": i, "frame": stem, "pose_id": view.pose_id, **view_stats(unc, cfg.opacity_threshold),
               "out_of_bounds": bool(oob[i])}
        if view.gt is not None:
            row.update(_gt_errors(rgb8, unc, view.gt))
        rows.append(row)
    bar.close()
    atomic_write_text(out / "split_all.txt", "".join(f"frame-{i:06d}\n" for i in range(len(views))))
    H, W = views[0].hw
    agg = {"n_views": len(views), "n_rendered": n_rendered, "n_skipped": len(views) - n_rendered,
           "n_out_of_bounds": int(oob.sum()), "image_hw": [H, W], "render_seconds": seconds,
           "rays_per_s": n_rendered * H * W / seconds if seconds > 0 else math.nan,
           "views_per_minute": 60.0 * n_rendered / seconds if seconds > 0 else math.nan,
           "opacity_threshold": cfg.opacity_threshold, "depth_range": list(depth_range)}
    for k in ("color_var_mean", "depth_var_mean", "opaque_fraction") + (("psnr", "depth_mae") if views[0].gt else ()):
        agg[f"mean_{k}"] = float(np.nanmean([r[k] for r in rows])) if rows else math.nan
    summary = {"out": str(out), "source": source, "views": rows, "aggregate": agg}
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "summary.csv", _csv(rows))
    log.info("rendered %d, skipped %d views into %s", n_rendered, len(views) - n_rendered, out)
    return summary


def _gt_errors(rgb8: np.ndarray, unc: dict, gt: Frame) -> dict:
    from .metrics import psnr

    valid = gt.valid
    err = np.abs(unc["depth"] - gt.depth)[valid]
    return {"psnr": psnr(rgb8 / 255.0, gt.rgb / 255.0), "depth_mae": float(err.mean()) if err.size else math.nan}


def _csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    cols = list(SUMMARY_COLUMNS) + [k for k in rows[0] if k not in SUMMARY_COLUMNS] if rows else list(SUMMARY_COLUMNS)
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


# --------------------------------------------------------------------------------------------
# CLI


def _cli(args) -> int:
    cfg = RenderConfig(run=args.run, candidates=args.candidates, split=args.split, out=args.out,
                       downscale=args.downscale, width=args.width, height=args.height, intrinsics=args.intrinsics,
                       opacity_threshold=args.opacity_threshold,
                       depth_range=tuple(args.depth_range) if args.depth_range else None, force=args.force,
                       previews=not args.no_previews, appearance=args.appearance)
    s = render_views(cfg)
    a = s["aggregate"]
    rate = f", {a['rays_per_s'] / 1e3:.1f}k rays/s ({a['views_per_minute']:.1f} views/min)" if a["n_rendered"] else ""
    extra = f", mean PSNR {a['mean_psnr']:.2f} dB" if "mean_psnr" in a else ""
    print(f"render: {a['n_rendered']} rendered, {a['n_skipped']} skipped of {a['n_views']} views "
          f"({a['image_hw'][1]}x{a['image_hw'][0]}){rate}{extra}; {a['n_out_of_bounds']} out of bounds -> {s['out']}")
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("render", help="render RGB-D views with colour/depth uncertainty from a fit run")
    p.add_argument("run", help="fit run folder")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--candidates", help="poses file to render (e.g. from `fastunc candidates`)")
    src.add_argument("--split", help="render this split of the run's scene instead (e.g. test)")
    p.add_argument("--out", help="output folder (default RUN/render/<poses stem> or RUN/render/split-<split>)")
    p.add_argument("--downscale", type=int, default=1, help="divide K and size (relative to the training resolution)")
    p.add_argument("--width", type=int, help="image width (with --height)")
    p.add_argument("--height", type=int, help="image height (with --width)")
    p.add_argument("--intrinsics", help="3x3 intrinsics file (default: the run's training K)")
    p.add_argument("--opacity-threshold", type=float, default=0.5,
                   help="depth PNG is 0 under this opacity; summary statistics use pixels above it (0.5)")
    p.add_argument("--depth-range", type=float, nargs=2, metavar=("NEAR", "FAR"),
                   help="depth preview range in metres (default 0 to half the scene AABB diagonal)")
    p.add_argument("--force", action="store_true", help="re-render complete views; accept a folder of another render")
    p.add_argument("--no-previews", action="store_true", help="skip previews/")
    p.add_argument("--appearance", choices=APPEARANCES, default="neutral",
                   help="a fit with per-frame colour transforms: render the neutral colour (default) or each view "
                   "with the mean transform of its nearest training cameras (the capture's exposure there)")
    p.set_defaults(func=_cli)
