"""The operator page in headless Chromium flying one LunarLander actor: latencies, and the page's screenshots.

Not a test: prints the request → answer wait and key → env latency (p50/p99) of a flight with ArrowUp
held for 0.3 s, then no key, released by Space after about 2 s, the heartbeat's gaps, the flight's
pauses for a silent page and its ends by the lease, and saves three screenshots in docs/: the page
asking (operator-asking.png), flying (operator-flying.png) and replaced by a second page
(operator-replaced.png).
Run: .venv/bin/python benchmarks/operator_page.py
"""

from __future__ import annotations

import logging
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from operator_rig import chromium, operator_rig  # noqa: E402

from deploy.launcher import free_endpoint  # noqa: E402

log = logging.getLogger("operator_page")
DOCS = ROOT / "docs"


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    log.setLevel(logging.INFO)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        overrides = ["operator.min_hold_s=30", "operator.offer_timeout_s=30"]
        with operator_rig(free_endpoint(), f"bench-{uuid.uuid4().hex[:8]}", tmp, overrides) as rig, \
                chromium(tmp / "profile") as browser:
            page = browser.new_page()
            page.goto(rig.url)
            page.wait_for_selector("#conn:text('connected')")
            actor = rig.actor(0, lambda step: (0.9, 0.35) if step == 0 else (0.1, 0.35), steps=1_000)
            actor.start()
            page.wait_for_selector("#alert.on")
            time.sleep(0.5)
            page.screenshot(path=str(DOCS / "operator-asking.png"))
            page.keyboard.down("ArrowUp")
            page.wait_for_function("document.body.dataset.flying !== '-1'")
            time.sleep(0.3)
            page.keyboard.up("ArrowUp")
            time.sleep(0.7)
            page.screenshot(path=str(DOCS / "operator-flying.png"))
            time.sleep(0.5)
            page.keyboard.press(" ")
            page.wait_for_function("document.body.dataset.flying === '-1'")
            stats = rig.backend.operator.stats()
            second = browser.new_page()
            second.goto(rig.url)
            page.wait_for_selector("#replaced.on")
            page.bring_to_front()
            page.screenshot(path=str(DOCS / "operator-replaced.png"))
        log.info("human steps %d, takeovers %d", stats["human_answers"], stats["takeovers"])
        for name in ("wait", "key_to_env", "heartbeat_gap"):
            log.info("%s: %s", name, {k: round(v, 2) for k, v in stats[name].items()})
        log.info("flight: ends %s, %d by the lease while the page was live, %d pauses for a silent page",
                 stats["ends"], stats["lease_ends_live"], stats["lease_lapses"])
        log.info("screenshots: %s", ", ".join(str(DOCS / f"operator-{n}.png") for n in ("asking", "flying", "replaced")))


if __name__ == "__main__":
    main()
