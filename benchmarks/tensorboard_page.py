"""TensorBoard's scalars page over run directories, in headless Chromium: docs/tensorboard.png.

Not a test: starts ``tensorboard --logdir LOGDIR`` on a free loopback port, waits until it lists the
runs, opens the scalars page filtered to the scalars the README names, prints how long the page took,
saves the screenshot and stops the TensorBoard it started.
Run: .venv/bin/python benchmarks/tensorboard_page.py runs [--out docs/tensorboard.png]
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "tests")]

from operator_rig import chromium  # noqa: E402

log = logging.getLogger("tensorboard_page")

TAGS = (r"learner/(loss|td_error|q_mean|updates_per_s|replay_fill|weight_version)|actor/(b_mean|lambda)"
        r"|episode/(return|expert_share)|eval/mean_return|expert/answers")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_runs(url: str, timeout: float = 60.0) -> list[str]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"{url}/data/runs", timeout=2) as reply:
                runs = json.load(reply)
            if runs:
                return runs
        except OSError:
            pass
        time.sleep(0.5)
    raise RuntimeError(f"TensorBoard at {url} listed no runs within {timeout:.0f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logdir", help="a run or study directory (or runs/)")
    parser.add_argument("--out", default=str(ROOT / "docs" / "tensorboard.png"), help="the screenshot (PNG)")
    parser.add_argument("--tags", default=TAGS, help="the tag filter (a regular expression)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    board = subprocess.Popen([sys.executable, "-m", "tensorboard.main", "--logdir", args.logdir, "--host", "127.0.0.1",
                              "--port", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        runs = wait_for_runs(url)
        log.info("TensorBoard lists %d runs: %s", len(runs), ", ".join(runs))
        with tempfile.TemporaryDirectory() as profile, chromium(Path(profile)) as browser:
            page = browser.new_page()
            page.set_viewport_size({"width": 1600, "height": 1350})
            page.set_default_timeout(120_000)                     # a loaded machine renders 12 charts slowly
            started = time.perf_counter()
            page.goto(f"{url}/#scalars&tagFilter={urllib.parse.quote(args.tags, safe='')}")
            page.wait_for_load_state("networkidle")
            page.wait_for_timeout(3000)
            print(f"scalars page loaded and settled in {time.perf_counter() - started:.1f} s")
            page.screenshot(path=args.out)
        print(f"screenshot: {args.out}")
    finally:
        board.terminate()
        board.wait(timeout=10)


if __name__ == "__main__":
    main()
