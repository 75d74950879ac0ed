#!/usr/bin/env python
"""Benchmark the Taichi kernels vs their PyTorch twins and one U-NeRF training step.

    python scripts/bench_kernels.py [--quick] [--json PATH]

Prints a table; the JSON holds composite/encode sps and ratios, train_step_sps and the floor
(FLOPs and bytes per sample, measured matmul rate). Same as ``fastunc bench-kernels``; the
logic lives in :mod:`fastunc.bench`. See docs/BENCHMARKS.md.
"""

import argparse
import sys

from fastunc.bench import add_arguments, run_cli

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(ap)
    sys.exit(run_cli(ap.parse_args()))
