"""How long ``fastunc view RUN`` takes to serve its page: starts it as a user would (a subprocess),
waits for the scene to be built (the URL line) and the page to answer HTTP 200, then stops it. ``--times N`` starts it N times in a row
(the first start after a fit builds the run's view caches; the later ones read them).

    python scripts/bench_viewer_startup.py runs/demo --times 3 [--port 8090] [--out docs/bench/x.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request


def serve_seconds(run: str, port: int, timeout: float) -> float:
    """Seconds from starting ``fastunc view RUN --port PORT`` to its scene being built (the line with the URL
    printed) and its page answering HTTP 200."""
    t0 = time.perf_counter()
    err = tempfile.TemporaryFile("w+")  # its progress bars: a pipe nobody reads would fill and block it
    proc = subprocess.Popen([sys.executable, "-m", "fastunc.cli", "view", run, "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=err, text=True, env=os.environ.copy())
    ready = threading.Event()

    def watch() -> None:
        for line in proc.stdout:
            if line.startswith("fastunc view:"):
                ready.set()
        ready.set()  # it exited: the loop below reports how

    threading.Thread(target=watch, daemon=True).start()
    try:
        if not ready.wait(timeout):
            raise TimeoutError(f"no URL printed after {timeout} s")
        while time.perf_counter() - t0 < timeout:
            if proc.poll() is not None:
                err.seek(0)
                raise RuntimeError(f"fastunc view exited with {proc.returncode}: {err.read()[-2000:]}")
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=1.0) as r:
                    if r.status == 200:
                        return time.perf_counter() - t0
            except OSError:
                pass
            time.sleep(0.05)
        raise TimeoutError(f"no page after {timeout} s")
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        err.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a run folder fastunc view shows")
    ap.add_argument("--times", type=int, default=3, help="starts in a row (default %(default)s)")
    ap.add_argument("--port", type=int, default=8090)
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for one start")
    ap.add_argument("--out", help="also write the seconds to this JSON file")
    args = ap.parse_args()
    secs = []
    for i in range(args.times):
        secs.append(serve_seconds(args.run, args.port, args.timeout))
        print(f"start {i + 1}: page served after {secs[-1]:.2f} s", flush=True)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"run": args.run, "serve_seconds": secs}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
