"""Progress bars off a terminal: a log gets a few lines, not one per update or postfix change."""

import io
import sys

from fastunc.progress import progress_bar


def test_log_gets_few_lines(monkeypatch):
    buf = io.StringIO()  # not a TTY
    monkeypatch.setattr(sys, "stderr", buf)
    bar = progress_bar(total=200, file=buf, desc="work")
    for i in range(200):
        bar.update(1)
        bar.set_postfix(loss=f"{i:.3f}")
    bar.close()
    redraws = buf.getvalue().count("\r") + buf.getvalue().count("\n")
    assert 1 <= redraws <= 4, buf.getvalue()[:500]
    assert "200/200" in buf.getvalue()  # the final state is written on close


def test_terminal_keeps_tqdm_defaults(monkeypatch):
    class Tty(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setattr(sys, "stderr", Tty())
    bar = progress_bar(total=3, file=io.StringIO())
    assert bar.mininterval < 1.0
    bar.close()
