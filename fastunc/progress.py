"""Progress bars: one place for how fastunc reports long work.

On a terminal a bar redraws about ten times a second; when stderr is not a terminal (a log file,
CI, ``nohup``) it writes a line at most every ``LOG_INTERVAL_S`` seconds instead of one per
update, so logs stay readable.
"""

from __future__ import annotations

import sys

from tqdm import tqdm

LOG_INTERVAL_S = 30.0


def progress_bar(iterable=None, **kwargs) -> tqdm:
    """``tqdm(iterable, **kwargs)`` with fastunc's defaults (see the module docstring)."""
    kwargs.setdefault("dynamic_ncols", True)
    if not sys.stderr.isatty():
        kwargs.setdefault("mininterval", LOG_INTERVAL_S)
    return tqdm(iterable, **kwargs)
