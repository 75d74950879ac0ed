"""Kernel benchmark: Taichi kernels vs their PyTorch twins, and one full U-NeRF training step.

``fastunc bench-kernels [--quick] [--field NAME:KEY=VAL[,KEY=VAL]] [--json PATH]`` and
``scripts/bench_kernels.py`` call :func:`run_kernel_bench`. Throughput is in samples per second (sps),
best of a few repeats, on the threads :func:`fastunc.threads.num_threads` allows. Each ``--field``
variant (:class:`fastunc.unerf.FieldConfig` fields, e.g. ``fp16:table_half=true`` or
``L8F4:n_levels=8,n_features=4``) times the same training step on the same rays beside the default.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import dataclass, field
import torch

from .io import atomic_write_json
from .kernels import HashGridConfig, OccupancyGrid, composite, composite_torch, hash_encode, hash_encode_torch
from .kernels.runtime import init_taichi
from .threads import num_threads


@dataclass
class KernelBenchConfig:
    quick: bool = False  # 2^18 samples only, fewer repeats (< 45 s)
    sizes_log2: tuple[int, ...] = (18, 19, 20)  # sample counts to time
    repeats: int = 3  # best-of repeats per measurement
    seed: int = 0
    field_variants: dict = field(default_factory=dict)  # name -> FieldConfig overrides, timed in the train step


def parse_overrides(spec: str, flag: str = "--row") -> tuple[str, dict]:
    """``NAME:key=val,key=val`` -> (NAME, {key: val}); values parsed as JSON where they parse.

    Raises ``SystemExit`` naming ``flag`` and the offending item (a command-line error)."""
    name, _, body = spec.partition(":")
    if not name or not body:
        raise SystemExit(f"{flag} {spec!r}: expected NAME:KEY=VAL[,KEY=VAL]")
    overrides = {}
    for item in body.split(","):
        key, eq, val = item.partition("=")
        if not eq or not key.strip():
            raise SystemExit(f"{flag} {spec!r}: {item!r} is not KEY=VAL")
        try:
            overrides[key.strip()] = json.loads(val)
        except json.JSONDecodeError:
            overrides[key.strip()] = val
    return name, overrides


def _best_time(fn, repeats: int) -> float:
    fn()  # warm-up (compiles kernels)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _put_result(q, fn, args):
    q.put(fn(*args))


def in_fresh_process(fn, *args):
    """``fn(*args)`` in a freshly spawned process (cold Taichi and torch, peak memory its own); its result.

    ``fn`` must be a module-level function of an importable module or script and its result picklable."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_put_result, args=(q, fn, args))
    p.start()
    res = q.get()
    p.join()
    return res


def machine_info() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "threads": num_threads(), "torch": torch.__version__, "python": platform.python_version(),
            "os": platform.platform()}


def matmul_gflops(repeats: int = 3) -> dict:
    """Measured fp32 (and bf16) GEMM rate of this machine at MLP-like shapes [2^18, 64] x [64, 64]."""
    out = {}
    for name, dt in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        a = torch.randn(1 << 18, 64).to(dt)
        b = torch.randn(64, 64).to(dt)
        t = _best_time(lambda: a @ b, repeats)
        out[name] = 2 * a.shape[0] * 64 * 64 / t / 1e9
    a = torch.randn(2048, 2048)
    t = _best_time(lambda: a @ a, repeats)
    out["fp32_square_2048"] = 2 * 2048**3 / t / 1e9
    return out


def _coherent_points(n: int, gen: torch.Generator) -> torch.Tensor:
    """[n, 3] points in [0, 1]^3 along random rays, 128 per ray (like NeRF samples)."""
    per = 128
    r = (n + per - 1) // per
    o = torch.rand(r, 3, generator=gen)
    d = torch.nn.functional.normalize(torch.randn(r, 3, generator=gen), dim=-1)
    t = torch.linspace(0.0, 0.5, per)
    return (o[:, None] + d[:, None] * t[None, :, None]).reshape(-1, 3)[:n].clamp(0, 1).contiguous()


def bench_encode(n: int, repeats: int, gen: torch.Generator) -> dict:
    cfg = HashGridConfig()
    aabb = torch.tensor([0.0, 0, 0, 1, 1, 1])
    x = _coherent_points(n, gen)
    table = cfg.init_table(gen).requires_grad_()
    res = {}
    # "taichi_half": the float16-gather lever (issue 13), same points and table
    for name, fn, kw in (("taichi", hash_encode, {}), ("torch", hash_encode_torch, {}),
                         ("taichi_half", hash_encode, {"table_half": True})):
        def fwd():
            with torch.no_grad():
                fn(x, table, aabb, cfg, **kw)

        def fwd_bwd():
            table.grad = None
            out = fn(x, table, aabb, cfg, **kw)
            out.backward(torch.ones_like(out))

        res[f"{name}_fwd_sps"] = n / _best_time(fwd, repeats)
        res[f"{name}_fwd_bwd_sps"] = n / _best_time(fwd_bwd, repeats)
    res["ratio"] = res["taichi_fwd_bwd_sps"] / res["torch_fwd_bwd_sps"]
    res["fwd_ratio"] = res["taichi_fwd_sps"] / res["torch_fwd_sps"]
    return res


def bench_composite(n: int, repeats: int, gen: torch.Generator, per_ray: int = 64) -> dict:
    r = n // per_ray
    info = torch.stack([torch.arange(r, dtype=torch.int32) * per_ray, torch.full((r,), per_ray, dtype=torch.int32)], 1)
    sig = (torch.rand(n, generator=gen) * 2.0).requires_grad_()
    rgb = torch.rand(n, 3, generator=gen).requires_grad_()
    sv = (torch.rand(n, generator=gen) * 0.01).requires_grad_()
    t = (torch.arange(per_ray, dtype=torch.float32) * 0.01 + 0.5).repeat(r)
    dl = torch.full((n,), 0.01)
    res = {}
    for name, fn in (("taichi", composite), ("torch", composite_torch)):
        def fwd():
            with torch.no_grad():
                fn(sig, rgb, sv, t, dl, info)

        def fwd_bwd():
            sig.grad = rgb.grad = sv.grad = None
            out = fn(sig, rgb, sv, t, dl, info)
            sum(o.sum() for o in out).backward()

        res[f"{name}_fwd_sps"] = n / _best_time(fwd, repeats)
        res[f"{name}_fwd_bwd_sps"] = n / _best_time(fwd_bwd, repeats)
    res["ratio"] = res["taichi_fwd_bwd_sps"] / res["torch_fwd_bwd_sps"]
    res["fwd_ratio"] = res["taichi_fwd_sps"] / res["torch_fwd_sps"]
    return res


def _box_room(gen: torch.Generator, n_rays: int, field_overrides: dict | None = None):
    """A 4 m box room: occupancy = a shell of cells at the walls; rays from near the centre with the
    wall distance as the depth guide."""
    from .unerf import FieldConfig, MarchConfig, UNeRF

    half = 2.0
    aabb = torch.tensor([-half - 0.1] * 3 + [half + 0.1] * 3)
    grid = OccupancyGrid(aabb, 128)
    c = grid.cell_centers()
    dist_to_wall = half - c.abs().max(1).values
    grid.occupied = (dist_to_wall.abs() < 0.06).to(torch.uint8)
    o = (torch.rand(n_rays, 3, generator=gen) - 0.5) * 0.5
    d = torch.nn.functional.normalize(torch.randn(n_rays, 3, generator=gen), dim=-1)
    t_wall = ((half * torch.sign(d) - o) / d).min(1).values
    model = UNeRF(FieldConfig(**(field_overrides or {})), aabb, seed=0)
    return model, grid, o.contiguous(), d.contiguous(), t_wall.contiguous(), MarchConfig()


def bench_train_step(repeats: int, gen: torch.Generator, n_rays: int = 4096, backend: str = "taichi",
                     field_overrides: dict | None = None) -> dict:
    """One U-NeRF training step: march + encode + MLP + composite + loss, forward and backward,
    plus the Adam update (``field_overrides``: :class:`fastunc.unerf.FieldConfig` fields of the field)."""
    from .unerf import render_rays

    from .fit import FitConfig, make_optimizer

    model, grid, o, d, t_wall, march = _box_room(gen, n_rays, field_overrides)
    opt = make_optimizer(model, FitConfig(backend=backend))
    target = torch.rand(n_rays, 3, generator=gen)
    stats = {}

    def step():
        jit = torch.rand(n_rays, generator=gen) * 0.999
        out = render_rays(model, grid, o, d, march, jitter=jit, guide_t=t_wall, prune=False, backend=backend)
        loss = ((out.color - target) ** 2).mean() + ((out.depth - t_wall) ** 2 / (out.depth_var + 1e-4)).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        stats["samples"] = out.n_samples

    best = _best_time(step, repeats)
    return {"sps": stats["samples"] / best, "rays_per_s": n_rays / best, "samples_per_ray": stats["samples"] / n_rays,
            "seconds": best, "bf16_mlp": model._bf16}


def mlp_flops_per_sample() -> dict:
    """Multiply-adds of the default U-NeRF MLPs per sample (forward), and the FLOPs of a train step."""
    from .unerf import FieldConfig

    cfg = FieldConfig()
    g = cfg.grid
    dens = g.out_dim * cfg.hidden + cfg.hidden * (1 + cfg.geo_dim)
    col = (cfg.geo_dim + cfg.sh_degree**2) * cfg.color_hidden + cfg.color_hidden**2 + cfg.color_hidden * 4
    macs = dens + col
    # forward + backward (input and weight gradients) = 3 GEMMs of the forward's size
    flops_train = 2 * macs * 3
    # bytes the kernels touch per sample (fp32): encode reads 8 corners x F per level (+ table grad
    # writes of the same), composite reads sigma, rgb, svar, t, delta and writes their gradients.
    bytes_encode = g.n_levels * 8 * g.n_features * 4 * 3
    bytes_composite = (1 + 3 + 1 + 1 + 1) * 4 * 2 + (1 + 3 + 1) * 4
    return {"mlp_macs_fwd": macs, "mlp_flops_train": flops_train, "encode_bytes_train": bytes_encode,
            "composite_bytes_train": bytes_composite}


def run_kernel_bench(cfg: KernelBenchConfig, progress=print) -> dict:
    """Run the benchmark; returns the JSON-able result (see the module docstring)."""
    init_taichi()
    gen = torch.Generator().manual_seed(cfg.seed)
    sizes = (18,) if cfg.quick else cfg.sizes_log2
    repeats = 1 if cfg.quick else cfg.repeats
    result: dict = {"machine": machine_info(), "quick": cfg.quick, "encode_by_size": {}, "composite_by_size": {}}
    for s in sizes:
        progress(f"encode 2^{s} ...")
        result["encode_by_size"][f"2^{s}"] = bench_encode(1 << s, repeats, gen)
        progress(f"composite 2^{s} ...")
        # a composite call takes milliseconds, where scheduler noise is +-50 %: best of at least 10
        result["composite_by_size"][f"2^{s}"] = bench_composite(1 << s, max(10, repeats), gen)
    # headline numbers: the largest size measured
    result["encode"] = result["encode_by_size"][f"2^{sizes[-1]}"]
    result["composite"] = result["composite_by_size"][f"2^{sizes[-1]}"]
    progress("train step ...")
    # the same rays for the default and every field variant (a fresh generator each)
    ts = bench_train_step(max(repeats, 2), torch.Generator().manual_seed(cfg.seed + 1))
    result["train_step"] = ts
    result["train_step_sps"] = ts["sps"]
    result["train_step_variants"] = {}
    for name, overrides in cfg.field_variants.items():
        progress(f"train step ({name}: {overrides}) ...")
        v = bench_train_step(max(repeats, 2), torch.Generator().manual_seed(cfg.seed + 1), field_overrides=overrides)
        result["train_step_variants"][name] = {**v, "field": overrides}
    if not cfg.quick:
        progress("train step (torch backend) ...")
        result["train_step_torch"] = bench_train_step(2, gen, backend="torch")
    progress("matmul rate ...")
    mm = matmul_gflops(repeats)
    fl = mlp_flops_per_sample()
    result["floor"] = {**fl, "matmul_gflops": mm,
                       "mlp_gflops_achieved": ts["sps"] * fl["mlp_flops_train"] / 1e9}
    rate = mm["bf16"] if ts["bf16_mlp"] else mm["fp32"]
    result["floor"]["fraction_of_matmul_rate"] = result["floor"]["mlp_gflops_achieved"] / rate
    result["floor"]["mlp_bound_sps"] = rate * 1e9 / fl["mlp_flops_train"]
    return result


def format_table(res: dict) -> str:
    lines = [f"machine: {res['machine']['cpu']}, {res['machine']['threads']} threads, torch {res['machine']['torch']}",
             "", "| op | samples | taichi fwd (Msps) | torch fwd (Msps) | taichi fwd+bwd (Msps) | torch fwd+bwd (Msps) | ratio fwd+bwd |",
             "|---|---|---|---|---|---|---|"]
    for op in ("encode", "composite"):
        for size, r in res[f"{op}_by_size"].items():
            lines.append(f"| {op} | {size} | {r['taichi_fwd_sps']/1e6:.2f} | {r['torch_fwd_sps']/1e6:.2f} | "
                         f"{r['taichi_fwd_bwd_sps']/1e6:.2f} | {r['torch_fwd_bwd_sps']/1e6:.2f} | {r['ratio']:.1f}x |")
            if "taichi_half_fwd_sps" in r:
                lines.append(f"| encode, fp16 table | {size} | {r['taichi_half_fwd_sps']/1e6:.2f} | | "
                             f"{r['taichi_half_fwd_bwd_sps']/1e6:.2f} | | |")
    ts = res["train_step"]
    lines += ["", f"train step (taichi): {ts['sps']/1e3:.0f}k samples/s, {ts['rays_per_s']/1e3:.1f}k rays/s, "
              f"{ts['samples_per_ray']:.1f} samples/ray, bf16 MLP: {ts['bf16_mlp']}"]
    for name, v in res.get("train_step_variants", {}).items():
        lines.append(f"train step (taichi, {name}: {v['field']}): {v['sps']/1e3:.0f}k samples/s, "
                     f"{v['rays_per_s']/1e3:.1f}k rays/s ({v['sps']/ts['sps']:.2f}x the default)")
    if "train_step_torch" in res:
        tt = res["train_step_torch"]
        lines.append(f"train step (torch):  {tt['sps']/1e3:.0f}k samples/s ({ts['sps']/tt['sps']:.1f}x slower than taichi)")
    fl = res["floor"]
    lines.append(f"floor: MLP {fl['mlp_flops_train']/1e3:.1f} kFLOP/sample (train), encode {fl['encode_bytes_train']} B, "
                 f"composite {fl['composite_bytes_train']} B; matmul fp32 {fl['matmul_gflops']['fp32']:.0f} / bf16 "
                 f"{fl['matmul_gflops']['bf16']:.0f} GFLOP/s; step reaches {fl['mlp_gflops_achieved']:.1f} GFLOP/s "
                 f"({100*fl['fraction_of_matmul_rate']:.0f}% of the matmul rate; MLP-only bound {fl['mlp_bound_sps']/1e3:.0f}k sps)")
    return "\n".join(lines)


def add_arguments(p) -> None:
    p.add_argument("--quick", action="store_true", help="2^18 samples only (under 45 s)")
    p.add_argument("--field", action="append", default=[], metavar="NAME:KEY=VAL[,KEY=VAL]",
                   help="also time the train step with these FieldConfig fields (repeatable)")
    p.add_argument("--json", metavar="PATH", help="write the results as JSON")


def run_cli(args) -> int:
    """Run, print the table, optionally write JSON (``fastunc bench-kernels`` and the script)."""
    from .unerf import FieldConfig

    variants = dict(parse_overrides(spec, "--field") for spec in args.field)
    for name, overrides in variants.items():
        try:
            FieldConfig(**overrides)
        except TypeError as e:
            raise SystemExit(f"--field {name}: {e}") from None
    res = run_kernel_bench(KernelBenchConfig(quick=args.quick, field_variants=variants),
                           progress=lambda m: print(m, flush=True))
    print(format_table(res))
    if args.json:
        atomic_write_json(args.json, res)
        print(f"wrote {args.json}")
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("bench-kernels", help="benchmark the Taichi kernels against their PyTorch twins")
    add_arguments(p)
    p.set_defaults(func=run_cli)
