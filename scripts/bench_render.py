#!/usr/bin/env python
"""Render benchmark: U-NeRF inference rays/s (no backward) and candidate views per minute.

    python scripts/bench_render.py --run RUN [--views 6] [--width W --height H] [--step S]
                                   [--exit-sample on|off] [--json PATH]

Renders ``--views`` candidate views (``fastunc.candidates.make_candidates``, seed 0) of a fit run at
its training resolution (or ``--width/--height``, same field of view) with ``render_image`` — the
exact path of ``fastunc render`` — after one warm-up view (kernel compilation), and reports
rays/s = pixels / seconds and views/minute.  Then one view is rendered again phase by phase
(the same calls ``render_rays`` makes) to show where the time goes: march, density pre-pass,
transmittance cut-off + truncation, hash encoding, MLPs, compositing, the exit sample (when the
run's ``MarchConfig.exit_sample`` is on, or ``--exit-sample on``).  Without ``--run`` a tiny
demo-scene fit is trained first (minutes on two cores); the redkitchen numbers in
docs/BENCHMARKS.md come from ``fastunc fit ../shared/data/7scenes-redkitchen --every 4 --downscale 2``.
Prints a table and writes JSON (``--json``, default ``bench_render.json`` in the current folder).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from fastunc.bench import machine_info
from fastunc.candidates import CandidateConfig, make_candidates
from fastunc.fit import FitConfig, fit, load_run
from fastunc.kernels import composite, march_rays, transmittance_cutoff, truncate_samples
from fastunc.kernels.runtime import init_taichi
from fastunc.scene import load_scene
from fastunc.unerf import RayBundleOutput, camera_rays, render_image, sh_encode, with_exit_sample


def tiny_demo_run(root: Path) -> Path:
    from fastunc.demo_scene import make_demo_scene

    scene = make_demo_scene(root / "demo", width=160, height=120, n_train=30, n_test=5)
    fit(FitConfig(scene=str(scene), out=str(root / "run"), iters=300, grid_warmup=100, grid_update_every=100),
        progress=True)
    return root / "run"


def profile_view(model, grid, march, K, c2w, H, W, chunk: int, backend: str) -> dict:
    """Seconds per phase of rendering one view, summed over chunks (render_rays, step by step), marching
    at ``march.render_step`` as render_image does."""
    march = march.for_render()
    K = torch.as_tensor(K, dtype=torch.float32)
    c2w = torch.as_tensor(c2w, dtype=torch.float32)
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    t = dict.fromkeys(("rays", "march", "density_prepass", "cutoff_truncate", "encode", "mlp", "composite",
                       "exit_sample"), 0.0)
    n_marched = n_kept = 0

    def tic(name, t0):
        t[name] += time.perf_counter() - t0
        return time.perf_counter()

    with torch.no_grad():
        for s in range(0, u.shape[0], chunk):
            t0 = time.perf_counter()
            o, d, _ = camera_rays(K, c2w, u[s:s + chunk], v[s:s + chunk])
            t0 = tic("rays", t0)
            smp = march_rays(o, d, grid, near=march.near, far=march.far, step=march.step,
                             max_samples=march.max_samples, backend=backend)
            n_marched += smp.n_samples
            t0 = tic("march", t0)
            sig = model.density(smp.positions, backend)
            t0 = tic("density_prepass", t0)
            keep = transmittance_cutoff(sig.contiguous(), smp.deltas, smp.packed_info, t_thresh=march.t_thresh)
            smp = truncate_samples(smp, keep)
            n_kept += smp.n_samples
            t0 = tic("cutoff_truncate", t0)
            h = model.encode(smp.positions, backend)
            t0 = tic("encode", t0)
            ray_sh = sh_encode(d, model.cfg.sh_degree)[smp.ray_indices.long()]
            with model._autocast():
                out = model.density_mlp(h)
                c = model.color_mlp(torch.cat([out[:, 1:], ray_sh.to(out.dtype)], -1))
            out, c = out.float(), c.float()
            sigma = torch.exp(out[:, 0])
            rgb = torch.sigmoid(c[:, :3])
            svar = torch.nn.functional.softplus(c[:, 3]) + model.cfg.svar_floor
            t0 = tic("mlp", t0)
            c = composite(sigma.contiguous(), rgb.contiguous(), svar.contiguous(), smp.t, smp.deltas,
                          smp.packed_info, t_thresh=march.t_thresh, backend=backend)
            t0 = tic("composite", t0)
            if march.exit_sample:
                out = RayBundleOutput(c.color, c.color_var, c.depth, c.depth_var, c.opacity, c.distortion,
                                      c.depth_median, smp.n_samples)
                with_exit_sample(out, model, grid.aabb, o, d, sh_encode(d, model.cfg.sh_degree), march.far,
                                 backend=backend)
                tic("exit_sample", t0)
    return {"seconds": t, "samples_marched_per_ray": n_marched / (H * W), "samples_kept_per_ray": n_kept / (H * W)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("--run", help="fit run folder (default: train a tiny demo-scene fit first)")
    ap.add_argument("--views", type=int, default=6, help="timed candidate views (default 6)")
    ap.add_argument("--width", type=int)
    ap.add_argument("--height", type=int)
    ap.add_argument("--step", type=float, help="override the render step (m; MarchConfig.render_step)")
    ap.add_argument("--exit-sample", choices=("on", "off"),
                    help="override the run's MarchConfig.exit_sample for rendering")
    ap.add_argument("--chunk", type=int, default=1 << 15)
    ap.add_argument("--json", default="bench_render.json")
    args = ap.parse_args()
    init_taichi()
    tmp = None
    run = Path(args.run) if args.run else None
    if run is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_render_")
        run = tiny_demo_run(Path(tmp.name))
    model, grid, cfg, ck = load_run(run)
    march = dataclasses.replace(cfg.march, render_step=args.step) if args.step else cfg.march
    if args.exit_sample:
        march = dataclasses.replace(march, exit_sample=args.exit_sample == "on")
    H0, W0 = ck["image_hw"]
    K = np.asarray(ck["K"], dtype=np.float64)
    H, W = (args.height, args.width) if args.width else (H0, W0)
    K = K.copy()
    K[0] *= W / W0
    K[1] *= H / H0
    train = load_scene(cfg.scene, downscale=cfg.downscale, names=list(ck["train_frames"])).frames
    cands = make_candidates(grid, np.stack([f.c2w for f in train]), K, (H, W),
                            CandidateConfig(n=args.views + 1, seed=0), backend=cfg.backend)
    render_image(model, grid, march, K, cands.c2w[0], H, W, chunk=args.chunk, backend=cfg.backend)  # warm-up
    per_view = []
    cpu0 = time.process_time()
    for T in cands.c2w[1:]:
        t0 = time.perf_counter()
        render_image(model, grid, march, K, T, H, W, chunk=args.chunk, backend=cfg.backend)
        per_view.append(time.perf_counter() - t0)
    cpu = time.process_time() - cpu0
    sec = float(np.sum(per_view))
    rays_s = args.views * H * W / sec
    # on a shared machine wall time includes waiting for the cores: CPU seconds bound what the
    # threads would do on cores of their own
    threads = machine_info()["threads"]
    rays_cpu_s = args.views * H * W / cpu
    prof = profile_view(model, grid, march, K, cands.c2w[1], H, W, args.chunk, cfg.backend)
    res = {"run": str(run), "scene": cfg.scene, "iteration": int(ck["iteration"]), "image_hw": [H, W],
           "views": args.views, "march": dataclasses.asdict(march), "field": dataclasses.asdict(cfg.field),
           "occupied_fraction": grid.occupied_fraction, "seconds_per_view": per_view,
           "rays_per_s": rays_s, "views_per_minute": 60.0 * args.views / sec, "cpu_seconds": cpu,
           "rays_per_cpu_s": rays_cpu_s, "rays_per_s_if_cores_free": rays_cpu_s * threads,
           "load_average": list(os.getloadavg()), "profile": prof,
           "machine": machine_info()}
    Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    total = sum(prof["seconds"].values())
    print(f"render benchmark: {Path(cfg.scene).name} run at iteration {res['iteration']}, {W}x{H}, "
          f"{machine_info()['threads']} threads, render step {march.for_render().step} m, exit sample "
          f"{'on' if march.exit_sample else 'off'}")
    print(f"  {'views':>6} {'s/view':>8} {'rays/s':>10} {'views/min':>10}")
    print(f"  {args.views:>6} {sec / args.views:>8.2f} {rays_s:>10.0f} {res['views_per_minute']:>10.1f}")
    print(f"  CPU time {cpu:.1f} s: {rays_cpu_s:.0f} rays per CPU-second, ~{rays_cpu_s * threads:.0f} rays/s "
          f"({60 * rays_cpu_s * threads / (H * W):.1f} views/min) on {threads} free cores; "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"  samples/ray marched {prof['samples_marched_per_ray']:.1f}, kept after cut-off "
          f"{prof['samples_kept_per_ray']:.1f}")
    print(f"  {'phase':<18} {'s':>7} {'share':>6}")
    for k, v in prof["seconds"].items():
        print(f"  {k:<18} {v:>7.3f} {100 * v / total:>5.1f}%")
    print(f"-> {args.json}")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
