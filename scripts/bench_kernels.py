#!/usr/bin/env python
"""Benchmark the Taichi kernels vs their PyTorch twins and one U-NeRF training step.

    python scripts/bench_kernels.py [--quick] [--json PATH]

Prints a table; the JSON holds composite/encode sps and ratios, train_step_sps and the floor
(FLOPs and bytes per sample, measured matmul rate). See docs/BENCHMARKS.md.
"""

import argparse
import sys

from fastunc.bench import KernelBenchConfig, format_table, run_kernel_bench, write_json_atomic


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2^18 samples only (under 45 s)")
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON")
    args = ap.parse_args(argv)
    res = run_kernel_bench(KernelBenchConfig(quick=args.quick), progress=lambda m: print(m, flush=True))
    print(format_table(res))
    if args.json:
        write_json_atomic(args.json, res)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
