"""Progress bars: one place for how fastunc reports long work.

On a terminal a bar redraws about ten times a second; when stderr is not a terminal (a log file,
CI, ``nohup``) it writes a line at most every ``LOG_INTERVAL_S`` seconds instead of one per
update, so logs stay readable.  ``set_postfix`` does not force a redraw (tqdm's default does, which
wrote a line per call into logs); the postfix shows at the next regular refresh.
"""

from __future__ import annotations

import sys

from tqdm import tqdm

LOG_INTERVAL_S = 30.0


class _Bar(tqdm):
    def set_postfix(self, ordered_dict=None, refresh=False, **kwargs):
        super().set_postfix(ordered_dict, refresh=refresh, **kwargs)


def progress_bar(iterable=None, **kwargs) -> tqdm:
    """``tqdm(iterable, **kwargs)`` with fastunc's defaults (see the module docstring)."""
    kwargs.setdefault("dynamic_ncols", True)
    if not sys.stderr.isatty():
        kwargs.setdefault("mininterval", LOG_INTERVAL_S)
    return _Bar(iterable, **kwargs)
