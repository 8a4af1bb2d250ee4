"""A whole ``udwer run --expert human`` whose only expert is the operator page in headless Chromium.

Not a test. A script plays the person: it reads the observation the page draws (the watched actor's,
``state.view.obs`` in the page), asks gymnasium's heuristic pilot what to do, and holds the keys of that
action (ArrowUp main engine, ArrowLeft / ArrowRight side engines, ArrowDown for engines off), as a
person at the keyboard would. An offer is taken by pressing the pilot's key, ArrowDown when it says
"no-op". The run uses the operator's defaults (the env's 50 Hz pace, the 150 ms lease) unless ``--set``
says otherwise, and stops when the greedy agent solves LunarLander (or at the step budget); the benchmark
prints, from the run's summary: env steps to solve, the person's steps, the flights (taken, ended by each
rule, ended by the lease while the page was live, paused for a silent page), the fallbacks, the key → env
latency p50/p99, the machine's load, and saves docs/operator.png taken mid-flight and, at the same moment,
docs/operator-cost.png: the drawn actor with the card of what the person has paid and the budget left.

Run: .venv/bin/python benchmarks/operator_solve.py [--actors N] [--steps N] [--set section.key=value ...]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from operator_rig import chromium  # noqa: E402

from deploy.launcher import free_endpoint  # noqa: E402
from expert_service.dataset import load_dataset  # noqa: E402
from expert_service.lunar_lander import heuristic_pilot  # noqa: E402

log = logging.getLogger("operator_solve")

KEYS = {0: {"ArrowDown"}, 1: {"ArrowLeft"}, 2: {"ArrowUp"}, 3: {"ArrowRight"}}
"""The keys a person holds for each LunarLander action (the page's key map; ArrowDown takes an offer or
holds control with the engines off)."""
NEXT_VIEW = """([episode, step]) => new Promise((resolve) => {
  const started = performance.now();
  const look = () => {
    const v = state.view;
    if ((v && (v.episode !== episode || v.step !== step)) || performance.now() - started > 100) {
      resolve({obs: v ? v.obs : null, episode: v ? v.episode : -1, step: v ? v.step : -1,
               flying: document.body.dataset.flying !== '-1',
               offered: document.getElementById('alert').classList.contains('on')});
    } else setTimeout(look, 1);
  };
  look();
})"""
"""What the script reads off the page, as soon as the watched actor has moved (or after 100 ms): the
observation it draws, which step that is, whether the person flies or is asked."""


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_for_url(path: Path, proc: subprocess.Popen, timeout: float = 180.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if path.exists() and path.read_text().strip():
            return path.read_text().strip()
        time.sleep(0.2)
    raise RuntimeError(f"no operator page URL in {path}")


def play(page, proc: subprocess.Popen, screenshot: Path, cost_screenshot: Path, screenshot_after_s: float) -> int:
    """Fly whatever the page offers until the run ends; returns how many key changes were made.

    Paced by the page: each look waits for the watched actor's next step, so a decision is made once per
    step shown, as soon as it is shown."""
    pilot = heuristic_pilot("LunarLander-v3")
    held: set[str] = set()
    changes, shot, started = 0, False, time.monotonic()
    last = [-1, -1]
    looks, flown, next_log = 0, 0, started + 10.0
    while proc.poll() is None:
        seen = page.evaluate(NEXT_VIEW, last)
        last = [seen["episode"], seen["step"]]
        looks += 1
        flown += seen["flying"]
        if time.monotonic() >= next_log:
            log.info("%d looks, %d while flying, %d key changes; at episode %d step %d", looks, flown, changes,
                     *last)
            next_log += 10.0
        want = KEYS[pilot(np.asarray(seen["obs"], np.float32))] if seen["obs"] and (seen["flying"] or seen["offered"]) else set()
        for key in held - want:
            page.keyboard.up(key)
        for key in want - held:
            page.keyboard.down(key)
        changes += want != held
        held = want
        if seen["flying"] and not shot and time.monotonic() - started > screenshot_after_s:
            page.screenshot(path=str(screenshot))
            scene, card = page.locator("#scene").bounding_box(), page.locator("#cost").bounding_box()
            page.screenshot(path=str(cost_screenshot), clip={"x": scene["x"], "y": scene["y"], "width": scene["width"],
                                                             "height": card["y"] + card["height"] - scene["y"]})
            shot = True
    return changes


def decision_lag(recording: Path, max_lag: int = 20) -> dict:
    """How stale the script's decisions were: for each lag k, the share of the person's steps whose action
    equals the pilot's on the observation k steps earlier (same episode); the best k is the lag."""
    d = load_dataset(recording)
    pilot = heuristic_pilot("LunarLander-v3")
    wanted = np.array([pilot(o) for o in d.obs], np.int64)
    human = np.flatnonzero(d.source == "human")
    agreement = {}
    for k in range(max_lag + 1):
        j = human - k
        ok = j >= 0
        j, i = j[ok], human[ok]
        same = (d.actor_id[j] == d.actor_id[i]) & (d.episode[j] == d.episode[i]) & (d.step[j] == d.step[i] - k)
        if same.any():
            agreement[k] = round(float((wanted[j[same]] == d.action[i[same]]).mean()), 3)
    best = max(agreement, key=agreement.get) if agreement else None
    return {"lag_steps": best, "agreement_at_lag": agreement.get(best), "agreement_at_0": agreement.get(0)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--actors", type=int, default=1)
    parser.add_argument("--steps", type=int, default=150_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--screenshot", default=str(ROOT / "docs" / "operator.png"))
    parser.add_argument("--cost-screenshot", default=str(ROOT / "docs" / "operator-cost.png"))
    parser.add_argument("--screenshot-after", type=float, default=20.0,
                        help="seconds after the page opened: the screenshots are taken at the first step flown after them")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        sets = args.overrides
        load_before = os.getloadavg()
        argv = [sys.executable, "-m", "deploy.cli", "run", "--expert", "human", "--http", f"127.0.0.1:{free_port()}",
                "--actors", str(args.actors), "--steps", str(args.steps), "--seed", str(args.seed),
                "--listen", free_endpoint(), "--run-id", f"solve-{uuid.uuid4().hex[:8]}", "--run-dir", str(run_dir),
                "--no-progress", *[a for s in sets for a in ("--set", s)]]
        log.info("%s", " ".join(argv[3:]))
        start = time.monotonic()
        with (Path(tmp) / "run.log").open("w") as out:
            proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            url = wait_for_url(run_dir / "expert" / "0.url", proc)
            with chromium(Path(tmp) / "profile") as browser:
                page = browser.pages[0] if browser.pages else browser.new_page()
                page.goto(url)
                page.wait_for_selector("#conn:text('connected')")
                changes = play(page, proc, Path(args.screenshot), Path(args.cost_screenshot), args.screenshot_after)
        finally:
            if proc.poll() is None:
                proc.terminate()
            proc.wait()
        summary = json.loads((run_dir / "summary.json").read_text())
        lag = decision_lag(run_dir / "expert")
        text = (Path(tmp) / "run.log").read_text()
        print(text[text.rfind("\nstatus "):])
    e = summary["expert"]
    result = {"status": summary["status"], "solved_at_env_steps": summary["solved_at_env_steps"],
              "env_steps": summary["env_steps"], "person_steps": summary["steps_by_source"].get("human", 0),
              "steps_by_source": summary["steps_by_source"], "flights": e["takeovers"], "flight_ends": e["ends"],
              "lease_ends_while_live": e["lease_ends_live"], "lease_pauses": e["lease_lapses"],
              "human_answers": e["human_answers"], "fallbacks": e["fallbacks"], "key_changes": changes,
              "key_to_env_ms": e["key_to_env_ms"], "response_latency_ms": e["response_latency_ms"],
              "final_eval": summary["final_eval"], "wall_seconds": round(time.monotonic() - start, 1),
              "decision_lag": lag, "load_avg_1_5_15": {"before": load_before, "after": os.getloadavg()}}
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
