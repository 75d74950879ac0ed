"""The ``fastunc`` command line: a thin argparse front over importable ``run_*`` functions.

Each stage module registers its own subcommands through ``register_cli(subparsers)``; the
modules are listed in :data:`COMMANDS`, by command. A command imports only its own module (a
subcommand's start-up pays for what it uses); ``fastunc`` alone and ``--help`` import them all.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from . import __version__
from .io import OutputError, describe_os_error

#: Command -> the module whose ``register_cli(subparsers)`` adds it, in help order.
COMMANDS: dict[str, str] = {
    "demo-scene": "fastunc.demo_scene",
    "fit": "fastunc.fit",
    "eval": "fastunc.nerf_eval",
    "candidates": "fastunc.candidates",
    "render": "fastunc.render_views",
    "bench-kernels": "fastunc.bench",
    "scr": "fastunc.scr_cli",  # scr train, scr predict
    "localize": "fastunc.localize",
    "select": "fastunc.select",
    "pipeline": "fastunc.pipeline",
    "demo": "fastunc.pipeline",
    "view": "fastunc.viewer",  # needs the viewer extra only when run
    "export": "fastunc.scene_view",
    "sweep": "fastunc.sweep",  # scenes x seeds, serially or as Ray tasks
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or with a known ``command`` only of that one: a command imports
    just its own module (``fastunc view`` then starts without torch or Taichi)."""
    parser = argparse.ArgumentParser(
        prog="fastunc",
        description="Uncertainty-aware visual localization: U-NeRF renders RGB-D views with "
        "per-pixel uncertainty to augment an evidential SCR network.",
    )
    parser.add_argument("--version", action="version", version=f"fastunc {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules = [COMMANDS[command]] if command in COMMANDS else list(dict.fromkeys(COMMANDS.values()))
    for name in modules:
        importlib.import_module(name).register_cli(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # the command is the first word that is not an option (fastunc's own options take no value)
    parser = build_parser(next((a for a in argv if not a.startswith("-")), None))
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
    except (ValueError, FileNotFoundError) as e:  # user errors: bad options, missing files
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
