"""Screenshot of ``fastunc view`` in headless Chromium (the README's docs/viewer.png; tests/test_scene_view.py).

    python scripts/viewer_screenshot.py RUN --out docs/viewer.png [--click candidate:3] [--size 1400x860]

Serves RUN with :func:`fastunc.viewer.start_viewer` (optionally showing one camera's panel, as a
click would), loads the page in headless Chromium (Debian package ``chromium``, driven over the
DevTools protocol) with every host but 127.0.0.1 unresolvable, waits until the viewer's GUI has
arrived and the canvas has settled, writes the screenshot, and fails if the 3-D canvas is blank or
the page asked for anything off this machine (the page's own network events).
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
#: The flags the project's tests use: no sandbox (root in CI), software GL, nothing phoning home.
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--enable-unsafe-swiftshader", "--hide-scrollbars", "--mute-audio",
                  "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1, EXCLUDE localhost")
#: A canvas with less of its area off the background colour counts as blank (an empty viewer page
#: with only the software-rendering notice measured 0.006; the tiny test run's scene 0.15).
BLANK_FOREGROUND = 0.03
#: Seconds between the screenshots that must agree, and by how much (foreground fraction) they may differ.
SETTLE_S, SETTLED_DELTA = 2.0, 0.01
#: JavaScript that removes the page's "Software WebGL rendering detected" notice (software GL, headless): a
#: screenshot shows the viewer, not a warning about the machine that took it. Returns how many it removed.
HIDE_NOTICES = """(() => { let n = 0;
  for (const el of document.querySelectorAll('*')) {
    if (el.childElementCount === 0 && el.textContent.trim() === 'Software WebGL rendering detected') {
      let card = el;  // up to the card that holds the notice's close button
      for (let i = 0; i < 10 && card.parentElement && !card.querySelector('button'); i++) card = card.parentElement;
      card.remove(); n++;
    }
  }
  return n; })()"""
LOCAL_URL = re.compile(r"^(https?|wss?)://(127\.0\.0\.1|localhost)(:\d+)?(/|$)|^(data|blob|chrome|about):")


def find_chromium() -> str | None:
    """Path of a Chromium binary on PATH, or None."""
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


class _DevTools:
    """A minimal Chrome DevTools Protocol client over the browser's websocket (``websockets`` comes
    with the viewer extra, as a dependency of viser): commands to one page session, events kept."""

    def __init__(self, ws_url: str):
        from websockets.sync.client import connect

        self.ws = connect(ws_url, max_size=None, open_timeout=30)
        self.next_id, self.events, self.session = 0, [], None

    def call(self, method: str, timeout_s: float = 60.0, **params) -> dict:
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params}
        if self.session is not None:
            msg["sessionId"] = self.session
        self.ws.send(json.dumps(msg))
        deadline = time.monotonic() + timeout_s
        while True:
            reply = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"DevTools {method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)


def chromium_screenshot(url: str, out, *, size: tuple[int, int] = (1400, 860), wait_text: str = "Clicked camera",
                        settle_s: float = 4.0, timeout_s: float = 180.0,
                        chromium: str | None = None) -> tuple[Path, list[str]]:
    """Load ``url`` in a fresh headless Chromium profile, wait until the page shows ``wait_text`` (the
    viewer's GUI has arrived) plus ``settle_s`` seconds of real time, then screenshot it until the 3-D
    canvas is not blank and two shots :data:`SETTLE_S` apart agree (a 200k-point cloud takes ~20 s to
    appear in software GL), or until ``timeout_s`` after loading; the last shot is written.

    Returns:
        ``(png path, URLs the page requested that are not on 127.0.0.1)`` (from the page's own
        network events, so the browser's background requests do not count).
    """
    chromium = chromium or find_chromium()
    if chromium is None:
        raise FileNotFoundError("no Chromium on PATH (Debian: apt-get install chromium)")
    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    with _profile_dir() as tmp:
        proc = subprocess.Popen([chromium, *CHROMIUM_FLAGS, f"--user-data-dir={tmp}/profile",
                                 "--remote-debugging-port=0", f"--window-size={size[0]},{size[1]}", "about:blank"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            ws_url, seen = None, []
            deadline = time.monotonic() + 60
            while ws_url is None and time.monotonic() < deadline:
                line = proc.stderr.readline()
                if not line and proc.poll() is not None:
                    break
                seen.append(line)
                m = re.search(r"DevTools listening on (ws://\S+)", line)
                ws_url = m.group(1) if m else None
            if ws_url is None:
                raise RuntimeError(f"chromium did not start (exit {proc.poll()}): {''.join(seen)[-2000:]}")
            threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()  # keep the pipe drained
            cdp = _DevTools(ws_url)
            target = cdp.call("Target.createTarget", url="about:blank")["targetId"]
            cdp.session = cdp.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
            cdp.call("Network.enable")
            cdp.call("Emulation.setDeviceMetricsOverride", width=size[0], height=size[1], deviceScaleFactor=1,
                     mobile=False)
            cdp.call("Page.navigate", url=url)
            deadline = time.monotonic() + timeout_s
            probe = f"document.body !== null && document.body.innerText.includes({json.dumps(wait_text)})"
            while not cdp.call("Runtime.evaluate", expression=probe).get("result", {}).get("value"):
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{url}: the page never showed {wait_text!r} in {timeout_s:.0f} s")
                time.sleep(0.5)
            time.sleep(settle_s)
            # a big cloud streams in and fades in over seconds (software GL): shoot until the canvas
            # shows something and two shots SETTLE_S apart agree, or the deadline passes
            last = None
            while True:
                cdp.call("Runtime.evaluate", expression=HIDE_NOTICES)
                png = base64.b64decode(cdp.call("Page.captureScreenshot", format="png")["data"])
                frac = canvas_stats(png)["foreground_fraction"]
                settled = last is not None and frac > BLANK_FOREGROUND and abs(frac - last) < SETTLED_DELTA
                if settled or time.monotonic() > deadline:
                    break
                last = frac
                time.sleep(SETTLE_S)
            out.write_bytes(png)
            urls = sorted({e["params"]["request"]["url"] for e in cdp.events
                           if e.get("method") == "Network.requestWillBeSent"})
            try:
                cdp.session = None
                cdp.call("Browser.close", timeout_s=10)
            except Exception:  # noqa: BLE001 - closing is best effort; the process is ended below
                pass
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
    return out, [u for u in urls if not LOCAL_URL.match(u)]


@contextlib.contextmanager
def _profile_dir():
    """A temporary Chromium profile folder, removed afterwards even while Chromium's helper processes,
    which outlive the browser by a moment, still write into it (retries for up to 5 s, then leaves
    what it cannot remove rather than failing the screenshot)."""
    tmp = tempfile.mkdtemp(prefix="fastunc-chromium-")
    try:
        yield tmp
    finally:
        for _ in range(20):
            try:
                shutil.rmtree(tmp)
                break
            except FileNotFoundError:
                break
            except OSError:  # "Directory not empty": a helper process wrote a file after the listing
                time.sleep(0.25)
        shutil.rmtree(tmp, ignore_errors=True)


def canvas_stats(png, panel_px: int = 340) -> dict:
    """How much the 3-D canvas shows: the screenshot (a PNG path or its bytes) left of the GUI panel
    (``panel_px`` wide, at the right), its share of pixels away from the background colour and its
    number of distinct colours."""
    import imageio.v3 as iio

    img = iio.imread(png)[..., :3]
    canvas = img[:, : max(1, img.shape[1] - panel_px)].reshape(-1, 3)
    bins = canvas.astype(np.int32) // 8  # 5-bit bins: ignore antialiasing noise
    packed = (bins[:, 0] << 10) | (bins[:, 1] << 5) | bins[:, 2]
    colors, counts = np.unique(packed, return_counts=True)
    top = int(colors[np.argmax(counts)])
    background = np.array([top >> 10, (top >> 5) & 31, top & 31]) * 8
    away = np.abs(canvas.astype(int) - background).max(-1) > 24
    return {"foreground_fraction": float(away.mean()), "colors": int(len(colors)), "shape": img.shape}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="a fit, render, select or pipeline folder")
    p.add_argument("--out", default="docs/viewer.png")
    p.add_argument("--click", default="", help="KIND:INDEX of a camera whose panel to show (train, candidate, query)")
    p.add_argument("--size", default="1400x860", help="window WxH")
    p.add_argument("--settle-s", type=float, default=4.0, help="seconds between the GUI arriving and the screenshot")
    args = p.parse_args(argv)
    from fastunc.viewer import start_viewer

    server, url, handles = start_viewer(args.run, port=8097)
    try:
        if args.click:
            kind, i = args.click.split(":")
            handles["show"](kind, int(i))
        w, h = (int(x) for x in args.size.split("x"))
        png, external = chromium_screenshot(url, args.out, size=(w, h), settle_s=args.settle_s)
    finally:
        server.stop()
    stats = canvas_stats(png)
    print(json.dumps({"screenshot": str(png), **stats, "external_requests": external}))
    if external:
        print(f"the page asked for other hosts: {external}", file=sys.stderr)
        return 1
    return 0 if stats["foreground_fraction"] > BLANK_FOREGROUND else 1


if __name__ == "__main__":
    sys.exit(main())
