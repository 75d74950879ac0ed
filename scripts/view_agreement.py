#!/usr/bin/env python
"""Do the rendered views' colours sit where their scene coordinates put them? Per view and per region.

A finetuning view teaches E-SCRNet "this colour pattern is at these scene coordinates". The coordinates
of a view come from the TSDF of the real frames ray-cast at its pose (``view_geometry = "tsdf"``, as
``fastunc scr train --extra`` loads it); its colour comes from the U-NeRF. Where the two disagree by a
few cm (a field fitted in a world a few cm off the scene's, a wrong pose), the view teaches the wrong
place. This script measures it with the colour check of training (:func:`fastunc.geometry.color_agreement`):
each view's pixels are back-projected at their TSDF depth into the view's ``--frames`` nearest real
training frames; of the pixels some frame sees (depth within 5 cm), the share whose colour agrees within
each tolerance (after that frame's median colour offset). Higher = colour and coordinates more
consistent with the real frames. Views are grouped by the capture region of their nearest training
frame (frame index // ``--region``), since offsets vary along the capture.

    python scripts/view_agreement.py --scene ../shared/data/7scenes-redkitchen --every 4 --downscale 2 \\
        --views plain=runs/rk2-vvc-plateau/selection.json --views refined=runs/rk2-vvc-praff-sw/selection.json \\
        [--tol 0.03 0.05 0.1] [--json docs/bench/view_agreement_redkitchen.json]

``--views NAME=PATH``: a selection file of ``fastunc select`` or a render folder (all its views), as
``--extra`` takes them. Writes a Markdown table to stdout (per set and region: views, seen share, agreeing
share per tolerance, mean distance to the nearest training camera) and, with ``--json``, per-view rows.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np

from fastunc.bench import machine_info
from fastunc.geometry import color_agreement
from fastunc.io import atomic_write_json
from fastunc.scene import load_scene
from fastunc.scr_data import extra_source, load_frames, nearest_frames
from fastunc.tsdf import fuse_tsdf


def view_rows(views, real, tsdf, tols, n_frames: int, region: int) -> list[dict]:
    """One row per view: ``name``, ``region`` (nearest real frame's index // region), ``nearest_m`` (its
    camera-centre distance), ``seen`` (share of the view's pixels some of its ``n_frames`` nearest real
    frames see) and ``agree`` ({tol: share of the seen pixels whose colour agrees})."""
    rows = []
    for v in views:
        depth = tsdf.raycast(v.K, v.c2w, *v.rgb.shape[:2])
        near_frames = nearest_frames(real, v.c2w, n_frames)  # nearest first
        others = [(o.rgb, o.depth, o.K, o.c2w) for o in near_frames]
        near = near_frames[0]
        agree = {}
        for tol in tols:
            seen, ok = color_agreement(v.rgb, depth, v.K, v.c2w, others, tol=tol)
            agree[f"{tol:g}"] = float(ok.sum() / max(int(seen.sum()), 1))
        rows.append({"name": v.name, "region": frame_index(near.name) // region,
                     "nearest_m": float(np.linalg.norm(near.c2w[:3, 3] - v.c2w[:3, 3])),
                     "seen": float(seen.mean()), "agree": agree})
    return rows


def frame_index(name: str) -> int:
    """The number in a frame name (``frame-000812`` -> 812)."""
    m = re.search(r"(\d+)$", name)
    if not m:
        raise ValueError(f"frame name {name!r} has no index")
    return int(m.group(1))


def table(sets: dict[str, list[dict]], tols, region: int) -> str:
    head = ["views", "frames", "n", "seen"] + [f"agree ≤ {t:g}" for t in tols] + ["nearest camera (m)"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for name, rows in sets.items():
        groups = [("all", rows)] + [(f"{r * region}–{(r + 1) * region - 1}", [x for x in rows if x["region"] == r])
                                    for r in sorted({x["region"] for x in rows})]
        for label, g in groups:
            cells = [name, label, str(len(g)), f"{np.mean([x['seen'] for x in g]):.3f}"]
            cells += [f"{np.mean([x['agree'][f'{t:g}'] for x in g]):.3f}" for t in tols]
            cells.append(f"{np.mean([x['nearest_m'] for x in g]):.2f}")
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", required=True, help="scene folder (the real training frames)")
    ap.add_argument("--split", default="train", help="split of the real frames (default train)")
    ap.add_argument("--every", type=int, default=4, help="every n-th frame of the split (default 4)")
    ap.add_argument("--downscale", type=int, default=2, help="image downscale (default 2)")
    ap.add_argument("--views", action="append", required=True, metavar="NAME=PATH",
                    help="a set of views: a selection file or a render folder (repeatable)")
    ap.add_argument("--tol", type=float, nargs="+", default=[0.03, 0.05, 0.1], help="colour tolerances")
    ap.add_argument("--frames", type=int, default=4, help="nearest real frames checked per view (default 4)")
    ap.add_argument("--region", type=int, default=100, help="frame indices per capture region (default 100)")
    ap.add_argument("--json", help="write the per-view rows and the machine here")
    args = ap.parse_args(argv)
    specs = {}
    for s in args.views:
        name, sep, path = s.partition("=")
        if not sep or not name or not path:
            ap.error(f"--views {s!r}: expected NAME=PATH")
        if name in specs:
            ap.error(f"--views: the name {name!r} is given twice")
        specs[name] = Path(path)
    if args.frames < 1 or args.region < 1 or args.every < 1 or args.downscale < 1 or any(t <= 0 for t in args.tol):
        ap.error("--frames, --region, --every, --downscale must be >= 1 and every --tol > 0")
    real = load_frames(args.scene, args.split, args.every, args.downscale)
    tsdf = fuse_tsdf(real, progress=True)
    sets, hw = {}, real[0].hw
    for name, path in specs.items():
        root, names = extra_source(path)
        views = load_scene(root, names=names).frames
        if views and views[0].hw != hw:
            ap.error(f"--views {name}: views are {views[0].hw[1]}x{views[0].hw[0]}, the real frames "
                     f"{hw[1]}x{hw[0]}; render at the training resolution")
        sets[name] = view_rows(views, real, tsdf, args.tol, args.frames, args.region)
    md = table(sets, args.tol, args.region)
    print(md)
    if args.json:
        atomic_write_json(args.json, {"scene": args.scene, "every": args.every, "downscale": args.downscale,
                                      "tols": args.tol, "frames": args.frames, "region": args.region,
                                      "views": {k: str(v) for k, v in specs.items()}, "machine": machine_info(),
                                      "sets": sets, "table": md})
    return 0


if __name__ == "__main__":
    sys.exit(main())
