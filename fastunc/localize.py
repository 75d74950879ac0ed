"""``fastunc localize MAP QUERY...``: poses of query images or a scene's split, with how far to trust each.

The localizer itself (the map, the net, RANSAC, the pose uncertainty and its calibration) is
:mod:`fastunc.localizer`; this module reads the queries, runs it and writes the outputs.

Queries: a scene's split (``fastunc localize MAP SCENE --split test``; ground truth from the scene),
or any images (``fastunc localize MAP photo.jpg photos/ 'shots/*.png'``): no pose or depth needed;
a ``NAME.pose.txt`` beside ``NAME[.color].png`` is taken as ground truth, a ``NAME.depth.png``
(uint16 mm) as depth with ``--rgbd``. Images of any size are scaled to the net's focal length;
intrinsics come from ``--intrinsics FILE`` (3×3, or ``fx fy cx cy``), else the map's camera scaled to
the image. MAP is an SCR run folder or checkpoint, or a pipeline folder (its finetuned net).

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
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .io import atomic_write_json, atomic_write_text, remove_stale_temps
from .metrics import auroc
from .localizer import (CALIB_SOURCES, ESTIMATE_BOUNDS, THRESHOLDS, LocalizeConfig, Localizer, calibration_subset,
                        read_intrinsics, summarize_errors)
from .plots import plot_cdf, plot_reliability, plot_trajectory
from .pose_calibration import BOUNDS, LEVERS, bound_coverage, fit_calibration, successes, uncertainty_report
from .pose_solvers import MODES
from .poses import read_pose_matrix, write_poses
from .progress import progress_bar
from .scr_data import load_frames

__all__ = ["expand_queries", "query_frames", "run_localize", "register_cli"]

log = logging.getLogger(__name__)

#: Image files taken as queries in a folder or a glob (depth images ``*.depth.*`` are not queries).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def _query_json(rec: dict) -> dict:
    """A query's ``queries.json`` record (module docstring)."""
    d = {"name": rec["name"], "ok": bool(rec["ok"]), "c2w": rec["c2w_est"].tolist() if rec["ok"] else None,
         "confidence": rec["confidence"], **{k: rec[k] for k in ESTIMATE_BOUNDS},
         "inliers": rec["n_inliers"], "correspondences": rec["n_corr"], "ms": 1e3 * rec["total_s"],
         "cov": rec.get("cov")}
    if rec["c2w_gt"] is not None:
        d.update({"t_err_m": rec["t_err_m"] if rec["ok"] else None, "r_err_deg": rec["r_err_deg"] if rec["ok"] else None})
    return d


# ----------------------------------------------------------------------------------------------
# queries


def expand_queries(entries: list[str]) -> list[tuple[str, Path]]:
    """``[("scene" | "image", path)]`` of the QUERY arguments: images, folders (a scene layout, else the
    images in it), globs. FileNotFoundError / ValueError name the argument."""
    from .scene_layouts import detect_layout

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
    # a query that is also a calibration query: a frame of the map's own scene among its held-out training frames
    # (rendered views live in another folder and are named alike, so they never count)
    own = Path(loc.ckpt["train_config"]["scene"]).resolve()
    scenes = ([Path(cfg.scene)] if not entries else []) + [p for k, p in entries if k == "scene"]
    calib_names = set(loc.calibration.sources.get("real", [])) if any(p.resolve() == own for p in scenes) else set()
    overlap = sorted(calib_names & {r["name"] for r in recs})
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
    remove_stale_temps(out)  # an earlier run killed mid-write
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
                    conf = np.array([cl.confidence(r) for r in gt])
                    unc["bounds_by_source"][src] = {**bound_coverage(gt, cl), "n_calibration": len(sub),
                                                    "auroc": auroc(1.0 - conf, ~successes(gt))}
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
    cols = ["name", "ok", "confidence", *ESTIMATE_BOUNDS, "inliers", "correspondences", "ms"]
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
                   help="how the error bounds are calibrated: one scale per radius (constant), scales regressed on "
                        "the query's measures (regression), or quantiles of the calibration queries weighted by how "
                        "alike their inlier ratio and covariance are (weighted) (default %(default)s)")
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
