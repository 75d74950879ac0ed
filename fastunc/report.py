"""The pipeline's report: ``RUN/report.md``, ``RUN/report.json`` and ``RUN/figures/`` of a run folder,
from the stage markers and outputs (:mod:`fastunc.stages`). Rewritten on every invocation (it is cheap).

``report.json``: ``scene``, ``run``, ``config`` (the pipeline config), ``results`` (one row per
localized net: ``model``, ``net``, ``data``, ``summary`` of :func:`fastunc.localizer.summarize_errors`),
the ``fit`` / ``candidates`` / ``render`` / ``selection`` summaries, ``figures``, ``stages`` (status and
seconds of each), ``comparison`` (:func:`comparison`), ``total_stage_seconds`` and
``this_invocation_seconds``.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .io import atomic_write_bytes, atomic_write_json, atomic_write_text, read_json
from .stages import NETS, STAGES, PipelineConfig, marker_path, read_marker

__all__ = ["write_report", "result_table", "uncertainty_table", "localize_hint", "comparison", "learning_curve_figures"]


def _fit_extras(f: dict) -> str:
    """The report's note on the fit's per-frame settings: colour transforms, and how far the cameras moved."""
    out = "; per-frame colour transform" if f.get("appearance") == "affine" else ""
    if f.get("pose_refinement"):
        m = f["pose_refinement"]
        out += (f"; cameras refined: moved {m['mean_cm']:.1f} cm (max {m['max_cm']:.1f}), {m['mean_deg']:.2f}° "
                f"(max {m['max_deg']:.2f}) on average; views are posed in the scene's world")
    return out


def _fmt_pair(a, b, digits=2) -> str:
    return f"{a:.{digits}f}, {b:.{digits}f}" if np.isfinite([a, b]).all() else "n/a"


def result_table(report: dict) -> str:
    """The Markdown result table of a pipeline report (also what ``fastunc demo`` prints)."""
    lines = ["| model | training data | median (cm, °) | mean (cm, °) | < 5 cm, 5° | < 10 cm, 10° | coord L1 (m) | "
             "RANSAC (ms) |", "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for row in report["results"]:
        s = row["summary"]
        lines.append(f"| {row['model']} | {row['data']} | {_fmt_pair(s['median_t_cm'], s['median_r_deg'])} | "
                     f"{_fmt_pair(s['mean_t_cm'], s['mean_r_deg'])} | {s['acc_5cm_5deg']:.1f} % | "
                     f"{s['acc_10cm_10deg']:.1f} % | {s['mean_coord_l1_m']:.3f} | {s['ransac_ms_mean']:.1f} |")
    return "\n".join(lines)


def uncertainty_table(report: dict) -> str:
    """How far each net's poses can be trusted (fastunc.pose_calibration): failure-detection AUROC (and the
    inlier count's), precision at 50 % coverage and its area, and the share of errors inside the 68 / 95 %
    bounds; empty for reports without it."""
    rows = [r for r in report["results"] if r.get("uncertainty")]
    if not rows:
        return ""
    lines = ["| model | failure AUROC (inlier count) | precision at 50 % | precision–coverage area | "
             "in t68 / t95 | in r95 | mean confidence |", "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for row in rows:
        u = row["uncertainty"]
        b = u["bounds"]
        inl = u["levers"].get("inliers", {}).get("auroc_raw", math.nan)
        lines.append(f"| {row['model']} | {u['auroc']:.3f} ({inl:.3f}) | {u['precision_at']['50']:.1f} % | "
                     f"{u['auc']:.1f} % | {b['t68']:.0f} / {b['t95']:.0f} % | {b['r95']:.0f} % | "
                     f"{row['summary'].get('mean_confidence', math.nan):.2f} |")
    return "\n".join(lines)


def localize_hint(run) -> str:
    """The one command that localizes a user's own photos against a pipeline run's map."""
    return f"localize your own photos against this map: fastunc localize {run} PHOTO.jpg [MORE.jpg | FOLDER | 'GLOB']"


def write_report(cfg: PipelineConfig, ran: set[str], seconds: float) -> dict:
    """``RUN/report.{md,json}`` and ``RUN/figures/`` from the stage markers and outputs."""
    from .plots import plot_cdf

    run = Path(cfg.out)
    markers = {s: read_marker(marker_path(run, s)) or {} for s in ("scene", *STAGES)}
    sel = read_json(run / "select" / "selection.json")
    names = [n for n in NETS if cfg.control or n != "control"]
    loc = {name: read_json(run / "localize" / name / "report.json") for name in names}
    scr_m, ft_m = markers["scr"]["summary"], markers["finetune"]["summary"]
    base_steps = " + ".join(str(n) for n in _cycle_steps(scr_m))
    data = {"real": f"{scr_m['n_real']} real frames ({base_steps} steps)",
            "control": f"the same real frames (+{(markers['control'].get('summary') or {}).get('steps')} steps)",
            "finetuned": f"real ∪ {len(sel['selected_frames'])} selected rendered views (+{ft_m['steps']} steps)"}
    results = [{"model": NETS[n][1], "net": n, "data": data[n], "summary": loc[n]["summary"],
                "uncertainty": loc[n].get("uncertainty")} for n in names]
    figs = run / "figures"
    curves = {r["model"]: (np.array([f["t_err_m"] for f in loc[r["net"]]["frames"]], float),
                           np.array([f["r_err_deg"] for f in loc[r["net"]]["frames"]], float)) for r in results}
    plot_cdf(figs / "cdf.png", curves)
    for src, dst in ((run / "localize" / "finetuned" / "trajectory.png", "trajectory.png"),
                     (run / "localize" / "finetuned" / "trajectory.pdf", "trajectory.pdf"),
                     (run / "select" / "selection.png", "selected_views.png")):
        if src.is_file():
            atomic_write_bytes(figs / dst, src.read_bytes())
        else:  # e.g. no view was selected: no stale figure of an earlier run
            (figs / dst).unlink(missing_ok=True)
    learning_curve_figures(run, figs, [n for n in names if n != "real"])
    stages = [{"stage": s, "status": "off" if (markers[s].get("summary") or {}).get("disabled") else
               "ran" if s in ran else "skipped", "seconds": float(markers[s].get("seconds", math.nan))} for s in ("scene", *STAGES) if markers[s]]
    report = {
        "scene": cfg.scene, "run": str(run), "config": asdict(cfg), "results": results,
        "fit": markers["fit"].get("summary", {}), "candidates": markers["candidates"].get("summary", {}),
        "render": {k: markers["render"].get("summary", {}).get(k) for k in
                   ("n_views", "image_hw", "rays_per_s", "mean_color_var_mean", "mean_depth_var_mean")},
        "selection": {"policy": sel["policy"], "k": sel["k"], "counts": sel["counts"],
                      "score_range": sel["score_range"], "selected_frames": sel["selected_frames"]},
        "figures": sorted(p.name for p in figs.glob("*.png")),
        "stages": stages,
        "comparison": comparison(results),
        "training": {n: {k: (markers[NETS[n][0]].get("summary") or {}).get(k) for k in ("steps", "val_frames", "stop")}
                     for n in names},
        "total_stage_seconds": float(np.nansum([s["seconds"] for s in stages])),
        "this_invocation_seconds": seconds,
    }
    atomic_write_json(run / "report.json", report)
    atomic_write_text(run / "report.md", _report_md(report))
    return report


def _cycle_steps(summary: dict) -> list[int]:
    """Steps each LR cycle of a training ran (its stop record's; older markers: the cap's cycles, or the steps)."""
    stop = summary.get("stop")
    if stop and all(c.get("end") is not None for c in stop["cycles"]):
        return [c["end"] - c["start"] for c in stop["cycles"]]
    return summary.get("cycles") or [summary["steps"]]


def training_lines(r: dict) -> list[str]:
    """The report's "why each E-SCRNet training stopped" table (plateau or cap, steps of the cap, and the
    validation error on the left-out training frames at each cycle's end)."""
    rows = []
    for row in r["results"]:
        t = (r.get("training") or {}).get(row["net"]) or {}
        stop = t.get("stop")
        if not stop:
            continue
        cyc = stop["cycles"]
        why = "; ".join(f"cycle {i + 1}: " + (f"plateau at step {c['plateau']}, annealed to {c['end']}"
                                                 if c["reason"] == "plateau" else f"{c['reason']} ({c['end']})")
                        for i, c in enumerate(cyc))
        vals = " → ".join(f"{100 * c['val_end']:.1f}" for c in cyc if c.get("val_end") is not None) or "–"
        rows.append(f"| {row['model']} | {stop['rule']} | {stop['stopped']} | {stop['steps']} of {stop['cap_steps']} | "
                    f"{why} | {vals} |")
    if not rows:
        return []
    n = next((t.get("val_frames") for t in (r.get("training") or {}).values() if t and t.get("val_frames")), 0)
    return ["Why each training stopped (the rule looks only at the validation error: the median scene-coordinate "
            f"error, cm, on {n} training-split frames the few-view setting leaves out; never at the test split):", "",
            "| model | rule | stopped by | steps of the cap | cycles | validation at each cycle's end (cm) |",
            "| --- | --- | --- | ---: | --- | --- |", *rows, ""]


def learning_curve_figures(run: Path, figs: Path, arms: list[str]) -> list[Path]:
    """``figs/learning_curve-{median,l1}.png``: the base E-SCRNet's learning curve, then each finetuning
    arm's (``finetuned``, ``control``) continuing from the base's last step, on the test split."""
    from .scr_train import plot_curves, read_curve

    base = read_curve(run / "scr")
    if not base:
        return []
    offset = base[-1]["step"]
    curves = {NETS["real"][1]: base}
    for name in arms:
        pts = read_curve(run / NETS[name][0])
        curves[NETS[name][1]] = [{**p, "step": p["step"] + offset} for p in pts]
    return plot_curves(curves, figs / "learning_curve", "E-SCRNet on the test split")


def comparison(results: list[dict]) -> dict:
    """The method's own comparison from a report's ``results``: views arm minus control (median cm,
    points at < 5 cm/5° and < 10 cm/10°) and control minus the base net's median (the plateau check:
    near 0 means the base had converged, so the views arm is not judged against extra steps)."""
    s = {r["net"]: r["summary"] for r in results}
    if "control" not in s or "finetuned" not in s:
        return {}
    v, c, b = s["finetuned"], s["control"], s["real"]
    return {"views_minus_control_median_cm": v["median_t_cm"] - c["median_t_cm"],
            "views_minus_control_acc5": v["acc_5cm_5deg"] - c["acc_5cm_5deg"],
            "views_minus_control_acc10": v["acc_10cm_10deg"] - c["acc_10cm_10deg"],
            "control_minus_base_median_cm": c["median_t_cm"] - b["median_t_cm"]}


def _comparison_lines(r: dict) -> list[str]:
    d = comparison(r["results"])
    if not d:
        return []
    better = d["views_minus_control_median_cm"] <= 0 and d["views_minus_control_acc5"] >= 0 \
        and d["views_minus_control_acc10"] >= 0
    return [f"**Views vs control**: median {d['views_minus_control_median_cm']:+.2f} cm, "
            f"{d['views_minus_control_acc5']:+.1f} points under 5 cm/5°, {d['views_minus_control_acc10']:+.1f} points "
            f"under 10 cm/10° ({'the views are no worse on all three' if better else 'the views lose on at least one'}). "
            f"Plateau check of the base net: the control's extra real-only steps moved the median by "
            f"{d['control_minus_base_median_cm']:+.2f} cm.",]


def _report_md(r: dict) -> str:
    c = r["config"]
    f, sel, cand, ren = r["fit"], r["selection"], r["candidates"], r["render"]
    pruned = ", ".join(f"{n} {k}" for k, n in sel["counts"]["pruned"].items() if n) or "none"
    lo, hi = sel["score_range"]["selected"]
    slo, shi = sel["score_range"]["scored"]
    lines = [
        f"# fastunc pipeline report: `{r['scene']}`",
        "",
        f"- scene `{r['scene']}`, run folder `{r['run']}`",
        f"- few-view: every K-th training frame, K = {c['every']}; image downscale {c['downscale']}",
        f"- U-NeRF: {f.get('train_frames')} frames at {f.get('image_hw', ['?', '?'])[1]}x{f.get('image_hw', ['?', '?'])[0]}, "
        f"{f.get('iters')} iterations, train PSNR {f.get('psnr') or math.nan:.2f} dB, depth MAE "
        f"{100 * (f.get('depth_mae_m') or math.nan):.1f} cm{_fit_extras(f)}",
        f"- candidates: {cand.get('n')} poses from {cand.get('proposals')} proposals (rejected {cand.get('rejected')}); "
        f"rendered at {ren.get('image_hw', ['?', '?'])[1]}x{ren.get('image_hw', ['?', '?'])[0]}",
        f"- selection ({sel['policy']} policy, k = {sel['k']}): {sel['counts']['selected']} of "
        f"{sel['counts']['views']} views kept; pruned: {pruned}; epistemic score of the scored views "
        f"{slo:.3g}..{shi:.3g}, of the selected {lo:.3g}..{hi:.3g}",
        "",
        "## Localization (test split)",
        "",
        result_table(r),
        "",
        *(["The control row was finetuned from the same E-SCRNet with the same settings, cap and stopping rule "
           "(each arm's steps below) on the real frames alone: the gap between it and the last row is what the selected views bring; the gap "
           "between the first two rows is what the extra steps bring.", "", *_comparison_lines(r), ""]
          if any(x["net"] == "control" for x in r["results"]) else []),
        *(["How far to trust each net's poses (calibrated on held-out training frames and the rendered views "
           "selection did not pick, never on the test queries; a failure is an error over 5 cm or 5°; "
           "`localize/NET/report.md` has every lever):", "", uncertainty_table(r), ""] if uncertainty_table(r) else []),
        "![error CDFs](figures/cdf.png)",
        "",
        *training_lines(r),
        *(["Learning curves (test-split localization during training; the finetuning arms continue from "
           "the base net's last step):", "", "![median error](figures/learning_curve-median.png) "
           "![coordinate L1](figures/learning_curve-l1.png)"]
          if "learning_curve-median.png" in r["figures"] else []),
        "",
        *(["![trajectory of the finetuned net](figures/trajectory.png)", ""] if "trajectory.png" in r["figures"] else []),
        "## Selected views",
        "",
        *(["RGB, colour σ, depth σ (0..0.3), κ weight (black = ignored pixel), E-SCRNet epistemic uncertainty "
           "(log scale); full list in `select/selection.csv`.", "", "![selected views](figures/selected_views.png)"]
          if "selected_views.png" in r["figures"] else
          ["No view was selected (all pruned: see `select/selection.csv` for each view's reason)."]),
        "",
        "## Wall time per stage",
        "",
        "| stage | this invocation | seconds |",
        "| --- | --- | ---: |",
    ]
    lines += [f"| {s['stage']} | {s['status']} | {s['seconds']:.1f} |" for s in r["stages"]]
    lines += [f"| **all stages** | | **{r['total_stage_seconds']:.1f}** |", ""]
    return "\n".join(lines)
