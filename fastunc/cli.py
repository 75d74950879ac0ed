"""The ``fastunc`` command line: a thin argparse front over importable ``run_*`` functions.

Each stage module registers its own subcommands through ``register_cli(subparsers)``; the
modules are listed in :data:`COMMAND_MODULES` (import is lazy so ``fastunc --help`` stays fast).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from . import __version__
from .io import OutputError, describe_os_error

# Stage modules that provide ``register_cli(subparsers)``, in help order.
COMMAND_MODULES: tuple[str, ...] = (
    "fastunc.demo_scene",
    "fastunc.fit",
    "fastunc.nerf_eval",
    "fastunc.candidates",
    "fastunc.render_views",
    "fastunc.bench",
    "fastunc.scr_train",
    "fastunc.localize",
    "fastunc.select",
    "fastunc.pipeline",  # pipeline and demo
    "fastunc.viewer",  # view (needs the viewer extra only when run)
    "fastunc.scene_view",  # export
    "fastunc.sweep",  # scenes x seeds, serially or as Ray tasks
)


class CLIError(Exception):
    """A user-facing error: printed as ``fastunc: error: ...`` with exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fastunc",
        description="Uncertainty-aware visual localization: U-NeRF renders RGB-D views with "
        "per-pixel uncertainty to augment an evidential scene-coordinate-regression network.",
    )
    parser.add_argument("--version", action="version", version=f"fastunc {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register_cli(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
        format="%(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except OutputError as e:  # an output the OS refused (disk full, permissions, a file in the way): fastunc.io
        print(f"fastunc: error: {e}", file=sys.stderr)
        return 1
    except (CLIError, ValueError, FileNotFoundError) as e:
        print(f"fastunc: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # any other write the OS refused, outside fastunc.io
        print(f"fastunc: error: {describe_os_error(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("fastunc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
