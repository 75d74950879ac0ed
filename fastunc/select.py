"""``fastunc select RENDER_DIR --scr SCR_RUN``: choose rendered views for finetuning (paper Sec. III-C).

Two steps, on the output of ``fastunc render`` (a frames-layout folder with ``summary.json`` and a
``frame-XXXXXX.unc.npz`` per view) and an E-SCRNet run trained on the real frames:

1. **Prune by render quality.**  A view falls for every test it fails (all are recorded, the first
   is its ``reason``), in this order, on the render summary's statistics over the view's opaque
   pixels (``opacity >= opacity_threshold`` of the render):

   ``no_opaque_pixels``  nothing rendered (the statistics are NaN).
   ``out_of_bounds``     the camera centre lies outside the fit's AABB (``prune_out_of_bounds``): the
                         field is only defined inside it, views from outside look through walls.
   ``too_close``         median rendered z-depth under ``z_min`` = **0.5 m**.  Paper: "views with
                         rendered depth smaller than z_min are too close to the scene structure".  The
                         median (not the minimum, which one floater decides) says where most of the
                         view is.  0.5 m is the near limit of the Kinect-class sensors that recorded
                         7-Scenes / 12-Scenes, so the real frames never saw the scene from closer and
                         U-NeRF has no supervision of detail at that scale; it also sits above the
                         0.3 m the candidate stage's probe rays already enforce.
   ``depth_var``         mean depth variance over ``max_depth_var`` = **0.1 m²** (σ_z ≈ 32 cm), twice
                         the per-pixel ignore threshold of SCR training (``TrainConfig.max_depth_var``,
                         0.05 m²).  The mean has a heavy tail: depth edges and partly observed pixels
                         (``render_image`` adds ``(1 − O)² D² / 3`` for a ray's unexplained mass)
                         carry variances of metres², and training masks those pixels anyway.  So the
                         view-level test is for views whose geometry is broadly wrong, not for views
                         with the usual share of bad pixels.  Measured on the demo scene (48
                         candidates): with the fit defaults (ζ = 1) the views' means span
                         0.001–0.055 m² (median 0.011) and nothing is pruned; with the earlier ζ = 0.5
                         they spanned 0.02–0.11 m² (median 0.046), where the pixel threshold itself
                         would have pruned 18 of 48 typical views and twice it pruned the worst two.
   ``color_var``         mean colour variance over ``max_color_var`` = **0.04** (σ_c ≈ 0.2 of the
                         [0, 1] range), twice ``TrainConfig.max_color_var``, by the same rule (demo
                         views: 0.001–0.003, far from it; real images render noisier).
   ``few_reliable_pixels``  (checked while scoring) fewer than ``min_reliable_fraction`` = **10 %** of
                         the net's output cells are reliable (below): the score would average a
                         handful of cells, and training would see almost nothing of the view.

2. **Score** each remaining view by its mean E-SCRNet epistemic uncertainty ``β / (ν (α − 1))`` (mean
   over x, y, z; the same quantity ``fastunc localize`` ranks correspondences by) over its
   **reliable** output cells: cells whose pixel (the cell centre, as SCR training samples it) has
   ``color_var <= pixel_max_color_var``, ``depth_var <= pixel_max_depth_var``,
   ``opacity >= pixel_min_opacity`` and a valid depth — exactly the pixels finetuning keeps
   (defaults: the :class:`fastunc.scr_train.TrainConfig` thresholds).  The views are read by
   :func:`fastunc.scr_data.load_render_views` (downscaled to the SCR net's training resolution) and
   predicted by :func:`fastunc.scr_predict.predict_frame`, the paths training and prediction use.

3. **Keep k** by the policy: ``high`` (the paper's: highest scores, most information gain), ``low``
   (lowest scores, the paper's control) or ``random`` (uniform without replacement, seeded by
   ``seed``).  Ties are broken by view index.  With fewer than k scored views all are kept (warning).

Output (default ``RENDER_DIR/selection-<policy>.json`` / ``.csv`` / ``.png``)::

    selection-<policy>.json  render_dir (relative to the file's folder), render_dir_abs (the same,
                             absolute: used when the file was copied elsewhere), scr_run, policy, k, config,
                             selected_frames (names, in rank order), counts, and one row per view:
                             index, frame, pose_id, status (selected | scored | pruned), reasons,
                             reason, score, reliable_fraction, rank (by score, 1 = highest), and
                             the summary's color_var_mean, depth_var_mean, depth_median
    selection-<policy>.csv   the same rows
    selection-<policy>.png   selected views: RGB | colour σ | depth σ | κ (0 = ignored) | epistemic

The JSON is what finetuning takes: ``fastunc scr train SCENE --extra selection-high.json``
(:func:`fastunc.scr_data.extra_source`) adds exactly the selected views, with κ weights.
"""

from __future__ import annotations

import argparse
import csv
import io
import logging
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from .io import atomic_write_json, atomic_write_png, atomic_write_text, read_json, remove_stale_temps
from .scene import load_scene
from .scr_data import STRIDE, load_render_views
from .scr_predict import load_checkpoint, predict_frame, uncertainty_preview
from .scr_train import TrainConfig
from .threads import torch_threads
from .viz import colorize, hstack_panels

__all__ = ["SelectConfig", "POLICIES", "PRUNE_REASONS", "prune_reasons", "reliable_cells", "view_score",
           "choose_views", "run_select", "register_cli"]

log = logging.getLogger(__name__)

POLICIES = ("high", "low", "random")
#: Pruning tests in the order they are reported (module docstring).
PRUNE_REASONS = ("no_opaque_pixels", "out_of_bounds", "too_close", "depth_var", "color_var", "few_reliable_pixels")
_TRAIN = TrainConfig(scene="")


@dataclass
class SelectConfig:
    """``fastunc select``: one field per option (module docstring for the defaults' reasons)."""

    render_dir: str  # render-stage folder (summary.json + frames/*.unc.npz)
    scr_run: str  # E-SCRNet run (folder or checkpoint) trained on the real frames
    k: int = 100  # views to keep
    policy: str = "high"  # high | low | random
    seed: int = 0  # seeds the random policy
    z_min: float = 0.5  # m: prune views whose median rendered z-depth is under this
    max_depth_var: float = 2 * _TRAIN.max_depth_var  # m²: prune views whose mean depth variance is over this
    max_color_var: float = 2 * _TRAIN.max_color_var  # prune views whose mean colour variance is over this
    prune_out_of_bounds: bool = True  # prune views whose camera centre is outside the fit's AABB
    min_reliable_fraction: float = 0.1  # prune views with fewer reliable output cells than this share
    pixel_max_color_var: float = _TRAIN.max_color_var  # a pixel is reliable with σ²_c at most this ...
    pixel_max_depth_var: float = _TRAIN.max_depth_var  # ... σ²_z (m²) at most this ...
    pixel_min_opacity: float = _TRAIN.min_opacity  # ... and opacity at least this (as SCR training)
    out: str = ""  # selection JSON ("" = RENDER_DIR/selection-<policy>.json); .csv and .png beside it
    previews: bool = True  # write the figure of the selected views
    max_preview_views: int = 8  # views in the figure (the first in rank order)
    threads: int = 0  # torch CPU threads (0 = FASTUNC_THREADS or the available cores)

    def __post_init__(self):
        if self.policy not in POLICIES:
            raise ValueError(f"policy: expected one of {POLICIES}, got {self.policy!r}")
        if int(self.k) != self.k or self.k < 1:
            raise ValueError(f"k: must be a positive integer, got {self.k}")
        for name in ("z_min", "max_depth_var", "max_color_var", "pixel_max_color_var", "pixel_max_depth_var"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        for name in ("min_reliable_fraction", "pixel_min_opacity"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: must be in [0, 1], got {getattr(self, name)}")

    def out_path(self) -> Path:
        return Path(self.out) if self.out else Path(self.render_dir) / f"selection-{self.policy}.json"

    def train_config(self, scene: str = "") -> TrainConfig:
        """The SCR training config whose pixel thresholds define "reliable" (load_render_views reads them)."""
        return TrainConfig(scene=scene, max_color_var=self.pixel_max_color_var,
                           max_depth_var=self.pixel_max_depth_var, min_opacity=self.pixel_min_opacity)


# ----------------------------------------------------------------------------------------------
# the three steps, on plain data (testable without a net or a render)


def prune_reasons(row: dict, cfg: SelectConfig) -> list[str]:
    """Render-quality tests a view fails (``PRUNE_REASONS`` order, ``few_reliable_pixels`` excepted).

    Args:
        row: the view's row of the render ``summary.json`` (``depth_median``, ``depth_var_mean``,
            ``color_var_mean``, ``out_of_bounds``; NaN statistics mean no opaque pixel).
    """
    stats = [float(row.get(k, math.nan)) for k in ("depth_median", "depth_var_mean", "color_var_mean")]
    if not all(math.isfinite(x) for x in stats):
        return ["no_opaque_pixels"]
    depth_median, depth_var, color_var = stats
    out = []
    if cfg.prune_out_of_bounds and bool(row.get("out_of_bounds", False)):
        out.append("out_of_bounds")
    if depth_median < cfg.z_min:
        out.append("too_close")
    if depth_var > cfg.max_depth_var:
        out.append("depth_var")
    if color_var > cfg.max_color_var:
        out.append("color_var")
    return out


def reliable_cells(weight_HW: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """[h, w] bool: output cells whose centre pixel ``(8i + 4, 8j + 4)`` has a nonzero training weight.

    ``weight_HW`` is :attr:`fastunc.scr_data.ViewTargets.weight` (κ, 0 where the pixel is over a
    threshold or has no valid depth); SCR training samples the targets at the same pixels.
    """
    h, w = hw
    return np.asarray(weight_HW)[STRIDE // 2::STRIDE, STRIDE // 2::STRIDE][:h, :w] > 0


def view_score(epistemic_hw: np.ndarray, reliable_hw: np.ndarray) -> tuple[float, float]:
    """``(score, reliable fraction)``: mean epistemic uncertainty over the reliable cells (NaN if none).

    Args:
        epistemic_hw: [h, w] or [h, w, 3] epistemic uncertainty (a trailing xyz axis is averaged).
        reliable_hw: [h, w] bool.
    """
    e = np.asarray(epistemic_hw, np.float64)
    if e.ndim == 3:
        e = e.mean(-1)
    m = np.asarray(reliable_hw, bool)
    if e.shape != m.shape:
        raise ValueError(f"view_score: epistemic map {e.shape} and reliable mask {m.shape} differ in shape")
    frac = float(m.mean()) if m.size else 0.0
    return (float(e[m].mean()) if m.any() else math.nan), frac


def choose_views(scores: dict[str, float], k: int, policy: str, seed: int = 0) -> list[str]:
    """The ``k`` names kept by ``policy`` from ``scores`` (name → score, in view order), in rank order.

    ``high``: highest first; ``low``: lowest first; ``random``: ``numpy.random.default_rng(seed)``
    draws ``k`` without replacement, returned in the drawn order.  Ties keep the view order.
    """
    if policy not in POLICIES:
        raise ValueError(f"policy: expected one of {POLICIES}, got {policy!r}")
    names = list(scores)
    k = min(int(k), len(names))
    if policy == "random":
        return [names[i] for i in np.random.default_rng(seed).permutation(len(names))[:k]]
    vals = np.array([scores[n] for n in names], np.float64)
    order = np.argsort(-vals if policy == "high" else vals, kind="stable")
    return [names[i] for i in order[:k]]


# ----------------------------------------------------------------------------------------------
# the stage


def _train_hw(tc: dict) -> tuple[int, int]:
    """(H, W) of the SCR run's real training frames (one frame of its split is read)."""
    sc = load_scene(tc["scene"], downscale=int(tc["downscale"]), split=tc["split"], every=10 ** 9)
    return sc.frames[0].hw


def run_select(cfg: SelectConfig) -> dict:
    """Prune, score and keep views (module docstring); writes the JSON, CSV and figure.

    Returns:
        the selection dict as written to the JSON (plus ``"json"``: its path).

    Raises:
        FileNotFoundError / ValueError naming the render folder, its summary or the SCR run.
    """
    t0 = time.perf_counter()
    root = Path(cfg.render_dir)
    summary = read_json(root / "summary.json") if root.is_dir() else None
    if summary is None:
        raise FileNotFoundError(f"{root}: no such render folder")
    rows = summary.get("views")
    if not isinstance(rows, list) or not rows:
        raise ValueError(f"{root / 'summary.json'}: no views (not a `fastunc render` summary?)")
    torch_threads(cfg.threads)
    net, ckpt = load_checkpoint(cfg.scr_run)
    if not net.evidential:
        raise ValueError(f"{cfg.scr_run}: selection needs the evidential head's epistemic uncertainty; "
                         "this is an L1 SCRNet")
    tc = ckpt["train_config"]
    out = cfg.out_path()
    # a killed earlier run of this selection (the folder may be the render folder: only its own files)
    remove_stale_temps(out.parent, [out.name, out.with_suffix(".csv").name, out.with_suffix(".png").name])

    views = []
    for r in rows:
        reasons = prune_reasons(r, cfg)
        views.append({"index": int(r["index"]), "frame": r["frame"], "pose_id": r.get("pose_id", r["frame"]),
                      "status": "pruned" if reasons else "scored", "reasons": reasons,
                      "score": math.nan, "reliable_fraction": math.nan, "rank": None,
                      **{k: r.get(k, math.nan) for k in ("color_var_mean", "depth_var_mean", "depth_median")}})
    todo = [v["frame"] for v in views if not v["reasons"]]
    by_name = {v["frame"]: v for v in views}
    maps: dict[str, dict] = {}
    if todo:
        targets = load_render_views(root, ckpt["center"], cfg.train_config(), hw=_train_hw(tc), names=todo)
        loaded = {t.name for t in targets}
        for name in todo:
            if name not in loaded:  # load_scene dropped it: no valid depth pixel
                by_name[name]["reasons"] = ["no_opaque_pixels"]
        for t in targets:
            pred = predict_frame(net, t.rgb, ckpt["center"])
            epi = pred["epistemic"].mean(-1)
            rel = reliable_cells(t.weight, epi.shape)
            score, frac = view_score(epi, rel)
            v = by_name[t.name]
            v["score"], v["reliable_fraction"] = score, frac
            if frac < cfg.min_reliable_fraction or not rel.any():
                v["reasons"] = ["few_reliable_pixels"]
            maps[t.name] = {"target": t, "epistemic": pred["epistemic"], "reliable": rel}
    for v in views:
        v["status"] = "pruned" if v["reasons"] else "scored"
        v["reason"] = v["reasons"][0] if v["reasons"] else ""
    scores = {v["frame"]: v["score"] for v in views if v["status"] == "scored"}
    for rank, name in enumerate(choose_views(scores, len(scores), "high"), 1):
        by_name[name]["rank"] = rank
    chosen = choose_views(scores, cfg.k, cfg.policy, cfg.seed)
    for name in chosen:
        by_name[name]["status"] = "selected"
    if len(chosen) < cfg.k:
        log.warning("select: only %d views survived pruning, fewer than k = %d: all are kept", len(chosen), cfg.k)

    abs_root = root.resolve()
    rel_root = os.path.relpath(abs_root, out.resolve().parent)
    counts = {"views": len(views), "scored": len(scores), "selected": len(chosen),
              "pruned": {r: sum(v["reason"] == r for v in views) for r in PRUNE_REASONS}}
    sel_scores = [scores[n] for n in chosen]
    result = {"render_dir": rel_root, "render_dir_abs": str(abs_root), "scr_run": str(cfg.scr_run), "policy": cfg.policy, "k": cfg.k,
              "config": asdict(cfg), "selected_frames": chosen, "counts": counts,
              "score_range": {"scored": [min(scores.values(), default=math.nan), max(scores.values(), default=math.nan)],
                              "selected": [min(sel_scores, default=math.nan), max(sel_scores, default=math.nan)]},
              "seconds": time.perf_counter() - t0, "views": views}
    atomic_write_json(out, result)
    atomic_write_text(out.with_suffix(".csv"), _csv(views))
    if cfg.previews and chosen:
        shown = [maps[n] for n in chosen[: cfg.max_preview_views]]
        atomic_write_png(out.with_suffix(".png"), selection_figure(root, shown, maps))
    log.info("select %s: kept %d of %d views (%d scored; pruned %s) in %.1f s -> %s", cfg.policy, len(chosen),
             len(views), len(scores), {r: n for r, n in counts["pruned"].items() if n}, result["seconds"], out)
    return {**result, "json": str(out)}


_CSV_COLS = ("index", "frame", "pose_id", "status", "reason", "reasons", "score", "rank", "reliable_fraction",
             "color_var_mean", "depth_var_mean", "depth_median")


def _csv(views: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_CSV_COLS, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for v in views:
        row = {k: (f"{x:.6g}" if isinstance(x, float) else x) for k, x in v.items()}
        row["reasons"] = "+".join(v["reasons"])
        row["rank"] = "" if v["rank"] is None else v["rank"]
        w.writerow(row)
    return buf.getvalue()


def selection_figure(render_dir: Path, shown: list[dict], maps: dict) -> np.ndarray:
    """One row per view: RGB | colour σ | depth σ | κ (black = ignored) | epistemic (log, shared range)."""
    logs = np.log10(np.maximum(np.concatenate([m["epistemic"].mean(-1).ravel() for m in maps.values()]), 1e-12))
    lo, hi = np.percentile(logs, [1, 99])
    panels = []
    for m in shown:
        t = m["target"]
        H, W = t.weight.shape
        with np.load(Path(render_dir) / "frames" / f"{t.name}.unc.npz") as z:
            sig = {k: cv2.resize(np.sqrt(np.maximum(z[k], 0)), (W, H), interpolation=cv2.INTER_AREA)
                   for k in ("color_var", "depth_var")}
        epi = uncertainty_preview(m["epistemic"], lo, hi)
        epi = np.ascontiguousarray(cv2.resize(epi, (W, H), interpolation=cv2.INTER_NEAREST))
        panels += [(t.name, t.rgb), ("color sigma", colorize(sig["color_var"], "inferno", 0.0, 0.3)),
                   ("depth sigma", colorize(sig["depth_var"], "inferno", 0.0, 0.3)),
                   ("kappa", colorize(t.weight, "viridis", 0.0, 1.0, invalid=t.weight <= 0)),
                   ("epistemic", epi)]
    return hstack_panels(panels, cols=5)


# ----------------------------------------------------------------------------------------------
# CLI


def _cli(args: argparse.Namespace) -> int:
    d = {k: v for k, v in vars(args).items() if k in SelectConfig.__dataclass_fields__ and v is not None}
    if args.pixel_thresholds:
        d["pixel_max_color_var"], d["pixel_max_depth_var"], d["pixel_min_opacity"] = args.pixel_thresholds
    d.update(scr_run=args.scr, previews=not args.no_previews)
    res = run_select(SelectConfig(**d))
    c = res["counts"]
    pruned = ", ".join(f"{n} {r}" for r, n in c["pruned"].items() if n) or "none"
    lo, hi = res["score_range"]["selected"]
    print(f"select ({res['policy']}): {c['selected']} of {c['views']} views kept, {c['scored']} scored, "
          f"pruned: {pruned}; selected scores {lo:.3g}..{hi:.3g} -> {res['json']}")
    return 0


def register_cli(sub) -> None:
    d = SelectConfig(render_dir="", scr_run="")
    p = sub.add_parser("select", help="prune rendered views by render uncertainty, keep the top k by E-SCRNet "
                       "epistemic uncertainty",
                       description="Prune the views of a render folder by their U-NeRF uncertainty and keep k by "
                       "their mean E-SCRNet epistemic uncertainty over reliable pixels (see fastunc/select.py). "
                       "The selection JSON is what `fastunc scr train --extra` takes.")
    p.add_argument("render_dir", metavar="RENDER_DIR", help="`fastunc render` output folder")
    p.add_argument("--scr", required=True, metavar="SCR_RUN", help="E-SCRNet run trained on the real frames")
    p.add_argument("-k", dest="k", type=int, help=f"views to keep (default {d.k})")
    p.add_argument("--policy", choices=POLICIES, help="high (default), low or random")
    p.add_argument("--seed", type=int, help="seed of the random policy (default 0)")
    p.add_argument("--z-min", type=float, help=f"prune views with median depth under this, m (default {d.z_min})")
    p.add_argument("--max-depth-var", type=float,
                   help=f"prune views with mean depth variance over this, m² (default {d.max_depth_var})")
    p.add_argument("--max-color-var", type=float,
                   help=f"prune views with mean colour variance over this (default {d.max_color_var})")
    p.add_argument("--min-reliable-fraction", type=float,
                   help=f"prune views with fewer reliable cells than this share (default {d.min_reliable_fraction})")
    p.add_argument("--pixel-thresholds", type=float, nargs=3, metavar=("COLOR_VAR", "DEPTH_VAR", "MIN_OPACITY"),
                   help="a pixel is reliable under these (default: scr train's "
                   f"{d.pixel_max_color_var} {d.pixel_max_depth_var} {d.pixel_min_opacity})")
    p.add_argument("--out", help="selection JSON (default RENDER_DIR/selection-POLICY.json; .csv/.png beside it)")
    p.add_argument("--threads", type=int)
    p.add_argument("--no-previews", action="store_true", help="skip the figure of the selected views")
    p.set_defaults(func=_cli)
