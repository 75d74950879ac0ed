#!/usr/bin/env python
"""E-SCRNet training-step speed: fp32 vs bf16 autocast, channels-last vs contiguous, torch.compile, crops, half
the crops, a frozen stem.

One process, the same batches, the same net shape, side by side (compare only within a run: the
hosts differ from session to session). Each variant is timed over ``--steps`` optimiser steps
after ``--warmup`` untimed ones (torch.compile's start-up is reported separately); the step is
forward + NIG loss + backward + Adam, as in ``fastunc scr train``; batch preparation (decode,
augmentation) is timed on its own. The crop row trains on random windows of half the side with 4× the
batch (the default at 320 px: the same pixels a step from 4× as many views); its ``images_per_s``
counts whole images' worth of pixels. Issue 41's levers: half the crops a step (half the pixels), and the first 3
or 5 convolutions frozen (``SCRNet.freeze``: no backward below the first trainable layer).

    python scripts/bench_scr_step.py [--scene PATH] [--downscale D] [--json out/bench_scr_step.json]

Default scene: RedKitchen at downscale 2 (320×240) when ``../shared/data/7scenes-redkitchen``
exists, else the demo scene (160×120, generated into the cache).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from fastunc.bench import machine_info
from fastunc.evidential import evidential_loss
from fastunc.scene import scene_bounds
from fastunc.scr_net import NetConfig, SCRNet
from fastunc.scr_data import SCRDataset, frame_targets, load_frames
from fastunc.scr_train import TrainConfig, resolve_batch, resolve_precision, trainable

REDKITCHEN = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes-redkitchen"
VARIANTS = (  # name, channels_last, bf16, compile, crop (side fraction), images' pixels a step, frozen convolutions
    ("fp32, channels-last, whole images", True, False, False, 1.0, 1.0, 0),
    ("fp32, contiguous, whole images", False, False, False, 1.0, 1.0, 0),
    ("bf16 autocast, channels-last, whole images", True, True, False, 1.0, 1.0, 0),
    ("fp32, channels-last, torch.compile, whole images", True, False, True, 1.0, 1.0, 0),
    ("fp32, channels-last, crops of half the side, 4x the batch", True, False, False, 0.5, 1.0, 0),
    ("fp32, channels-last, crops of half the side, 2x the batch (half the pixels)", True, False, False, 0.5, 0.5, 0),
    ("fp32, channels-last, crops, 4x the batch, first 3 convolutions frozen", True, False, False, 0.5, 1.0, 3),
    ("fp32, channels-last, crops, 4x the batch, first 5 convolutions frozen", True, False, False, 0.5, 1.0, 5),
)


def time_variant(ds: SCRDataset, rng, *, channels_last: bool, bf16: bool, compile_: bool, steps: int, warmup: int,
                 batch_size: float, freeze: int = 0) -> dict:
    torch.manual_seed(0)
    net = SCRNet(NetConfig(coord_scale=1.0)).train()
    if channels_last:
        net = net.to(memory_format=torch.channels_last)
    net.freeze(freeze)
    fwd = torch.compile(net) if compile_ else net
    opt = torch.optim.Adam(trainable(net), lr=1e-4)
    batches = [ds.sample(rng.integers(0, len(ds), ds.cfg.batch_size), rng) for _ in range(2)]
    if not channels_last:
        for b in batches:
            b["image_B3HW"] = b["image_B3HW"].contiguous()
    times = []
    t_first = None
    for i in range(warmup + steps):
        b = batches[i % 2]
        t = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            raw = fwd(b["image_B3HW"])
        loss = evidential_loss(raw.float(), b["coords_B3hw"], b["mask_Bhw"], b["weight_Bhw"], lam=0.01)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        dt = time.perf_counter() - t
        if i == 0:
            t_first = dt
        if i >= warmup:
            times.append(dt)
    med = float(np.median(times))
    return {"step_s": med, "steps_per_s": 1.0 / med, "images_per_s": batch_size / med, "first_step_s": t_first}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", help="scene folder (default: RedKitchen if present, else the demo scene)")
    ap.add_argument("--downscale", type=int, default=0, help="0: auto (images ~320 px wide)")
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--variants", default="all", help="comma-separated indices of VARIANTS (default all)")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.scene:
        scene = args.scene
    elif REDKITCHEN.is_dir():
        scene = str(REDKITCHEN)
    else:
        from fastunc.demo_scene import default_demo_scene

        scene = str(default_demo_scene())
    from fastunc.scr_train import auto_downscale

    ds_factor = args.downscale or auto_downscale(scene, "train")
    frames = load_frames(scene, "train", 4, ds_factor)
    center = np.mean(scene_bounds(frames), axis=0)
    targets = [frame_targets(f, center) for f in frames]
    # crops: the same pixels a step as --batch-size whole images (resolve_batch, as `fastunc scr train`)
    datasets = {(c, f): SCRDataset(targets, resolve_batch(TrainConfig(scene=scene, crop=c, batch_images=args.batch_size * f),
                                                          frames[0].rgb.shape[1])) for c, f in {v[4:6] for v in VARIANTS}}
    ds = datasets[1.0, 1.0]
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for _ in range(10):
        ds.sample(rng.integers(0, len(ds), args.batch_size), rng)
    prep_s = (time.perf_counter() - t) / 10
    picks = range(len(VARIANTS)) if args.variants == "all" else [int(i) for i in args.variants.split(",")]
    rows = []
    for i in picks:
        name, cl, bf16, comp, crop, share, freeze = VARIANTS[i]
        r = time_variant(datasets[crop, share], rng, channels_last=cl, bf16=bf16, compile_=comp, steps=args.steps,
                         warmup=args.warmup, batch_size=args.batch_size * share, freeze=freeze)
        rows.append({"variant": name, **r})
        print(f"{name}: {r['step_s'] * 1e3:.0f} ms/step, {r['images_per_s']:.1f} images/s (first step "
              f"{r['first_step_s']:.1f} s)", flush=True)
    base = rows[0]["step_s"] if rows else float("nan")
    for r in rows:
        r["speedup_vs_first"] = base / r["step_s"]
    h, w = frames[0].hw
    res = {**machine_info(), "torch_threads": args.threads, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
           "native_bf16": resolve_precision("auto") == "bf16", "torch": torch.__version__, "scene": scene,
           "image_hw": [h, w], "batch_size": args.batch_size, "batch_prep_s": prep_s, "rows": rows}
    print(f"\n{res['cpu']} ({res['cpu_capability']}, native bf16: {res['native_bf16']}), {args.threads} threads, "
          f"{args.batch_size} images of {w}x{h}; batch preparation {prep_s * 1e3:.1f} ms\n")
    print("| variant | ms / step | steps/s | images/s | × first row | first step (s) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['variant']} | {r['step_s'] * 1e3:.0f} | {r['steps_per_s']:.2f} | {r['images_per_s']:.1f} | "
              f"{r['speedup_vs_first']:.2f} | {r['first_step_s']:.1f} |")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
