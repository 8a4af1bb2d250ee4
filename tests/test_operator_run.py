"""A real ``udwer run --expert human`` with a person's page in headless Chromium: the person flies, control
goes back, the fallback answers an idle page, two waiting actors queue most uncertain first (at the start,
while λ is still 0, both ask at every step), and closing
the page mid-flight ends the person's control; then the replay, the guidance dataset, the expert's
recording and the summary all agree on what the person did."""

from __future__ import annotations

import contextlib
import json
import logging
import re
import socket
import time
from collections.abc import Iterator

import numpy as np
import pytest
from board_events import read_board, values
from conftest import SMALL_RUN, leftover_children, reap_group, start_udwer
from operator_rig import chromium

from expert_service.dataset import load_dataset
from learner.guidance_data import read_guidance
from protocol.messages import SOURCES

pytestmark = pytest.mark.system

HUMAN = SOURCES.index("human")
OPERATOR = ['operator.fallback="heuristic"', "operator.offer_timeout_s=1.0", "operator.min_hold_s=3.0",
            "control.query_timeout_s=2.0"]
"""The default lease; a hold of 3 s: the flight the closing page leaves ends by the lease, not by b < λ
(with a 0.5 s hold the faster learner's agent was certain enough to end it first)."""

log = logging.getLogger(__name__)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_for_file(path, proc, timeout=120.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and path.read_text().strip():
            return path.read_text().strip()
        assert proc.poll() is None, proc.stdout.read()
        time.sleep(0.1)
    raise AssertionError(f"no {path}")


def fly(page, seconds: float) -> None:
    """Wait for the alert, then hold ArrowUp (the main engine) for ``seconds``."""
    page.wait_for_selector("#alert.on", timeout=60_000)
    page.keyboard.down("ArrowUp")
    page.wait_for_function("document.body.dataset.flying !== '-1'", timeout=10_000)
    time.sleep(seconds)


def start_human_run(run_dir, endpoint: str, run_id: str, port: int, actors: int, steps: int, operator: list[str]):
    """``udwer run --expert human`` serving its page on ``port``, a small run of ``steps`` env steps."""
    overrides = [arg for item in operator for arg in ("--set", item)]
    return start_udwer(["run", "--expert", "human", "--http", f"127.0.0.1:{port}", "--actors", str(actors),
                        "--steps", str(steps), "--listen", endpoint, "--run-id", run_id, "--run-dir", str(run_dir),
                        "--no-progress", *SMALL_RUN, *overrides])


@contextlib.contextmanager
def person_page(tmp_path, run_dir, proc) -> Iterator:
    """The run's operator page, open and connected in headless Chromium."""
    url = wait_for_file(run_dir / "expert" / "0.url", proc)
    with chromium(tmp_path / "profile") as browser:
        page = browser.new_page()
        page.goto(url)
        page.wait_for_selector("#conn:text('connected')")
        yield page


def test_a_person_at_the_page_guides_a_real_run(tmp_path, endpoint, run_id):
    run_dir = tmp_path / "run"
    proc = start_human_run(run_dir, endpoint, run_id, free_port(), actors=2, steps=8000, operator=OPERATOR)
    try:
        with person_page(tmp_path, run_dir, proc) as page:
            queue = page.wait_for_function("""() => {
                const items = [...document.querySelectorAll('#queue li[data-actor]')];
                return items.length === 2 && {alert: document.getElementById('alert').dataset.actor,
                    queue: items.map((e) => [Number(e.dataset.actor), Number(e.dataset.priority)])};
            }""", timeout=60_000).json_value()
            (head, head_priority), (_, tail_priority) = queue["queue"]
            assert head_priority >= tail_priority and queue["alert"] == str(head)   # most uncertain first
            fly(page, 0.6)
            page.keyboard.up("ArrowUp")                                  # now no key: the person's no-op ...
            page.wait_for_function("document.body.dataset.flying === '-1'", timeout=60_000)  # ... until b < λ
            fly(page, 0.4)
            closed = time.monotonic()
            page.close()                                                  # mid-flight, ArrowUp still down
        out, _ = proc.communicate(timeout=600)
        assert proc.returncode == 0, out
        assert leftover_children(run_dir) == []
    finally:
        reap_group(proc)
    log.info(f"the run ended {time.monotonic() - closed:.0f} s after the page closed")

    answers = load_dataset(run_dir / "expert")
    flown = (answers.source == "human") & answers.intervene
    guidance = read_guidance([run_dir / "guidance.msgpack"])
    human_rows = [(c.obs[i].tobytes(), int(c.action[i])) for c in guidance for i in np.flatnonzero(c.source == HUMAN)]
    assert sorted(human_rows) == sorted((o.tobytes(), int(a)) for o, a in zip(answers.obs[flown], answers.action[flown]))

    actions = "".join(str(a) for a in answers.action[flown][np.argsort(answers.wall_time[flown], kind="stable")])
    # ArrowUp held, no key until b < λ; ArrowUp again (the closing page may release it before its socket goes)
    assert re.fullmatch(r"2{5,}0*2+0*", actions), actions

    stats = json.loads((run_dir / "expert" / "0.stats.json").read_text())
    # Each takeover ended by a rule: by b < λ after the first flight, and when the page closed by its hiding
    # (a closing tab is hidden first) or by the lease (its socket went).
    # A heartbeat that slips past the lease on a loaded machine pauses a flight (counted in lease_lapses);
    # one silent for a whole second would end it by the lease and count in lease_ends_live (reported, not
    # asserted: it is the load's). Never by a release: the page never sent one.
    ends = {k: v for k, v in stats.items() if k.startswith("ended_")}
    assert stats["ended_b_below_lambda"] >= 1 and ends.get("ended_released", 0) == 0
    assert ends.get("ended_lease", 0) + ends.get("ended_hidden", 0) >= 1
    assert stats["takeovers"] == sum(ends.values()) >= 2

    summary = json.loads((run_dir / "summary.json").read_text())
    e = summary["expert"]
    assert summary["steps_by_source"]["human"] == e["human_answers"] == int(flown.sum()) == len(human_rows)
    assert e["fallbacks"]["heuristic"] >= 1 and summary["steps_by_source"]["heuristic"] == e["fallbacks"]["heuristic"]
    assert summary["guidance"]["rows"] == summary["expert_steps"] and e["response_latency_ms"]["p99"] > 0
    assert e["takeovers"] == stats["takeovers"] and e["ends"] == {k.removeprefix("ended_"): v for k, v in ends.items()}
    assert e["lease_ends_live"] == stats["lease_ends_live"] and e["lease_lapses"] == stats["lease_lapses"]
    assert "human answers" in out and "fallbacks" in out and "while the page was live" in out

    board = read_board(run_dir / "tb")["expert-0"]                      # TensorBoard saw the person too
    assert 1 <= max(values(board["operator/human_answers"])) <= e["human_answers"]
    assert 1 <= max(values(board["operator/takeovers"])) <= stats["takeovers"]
    assert max(values(board["fallbacks/heuristic"])) >= 1 and max(values(board["latency/wait_p99_ms"])) > 0


COST_CARD = "({...document.getElementById('cost').dataset})"


def test_the_page_shows_the_person_the_cost_the_run_counts(tmp_path, endpoint, run_id):
    """A person flies until the expert budget (1 s of flying: 50 steps) is spent. While the run goes on the
    page's card counts the person's steps as the actor does (the budget left is the share not used), and when
    the run ends the card shows what the summary counts: steps flown, handovers, steps attended by the
    summary's rule, and no budget left."""
    run_dir = tmp_path / "run"
    operator = ["operator.offer_timeout_s=1.0", "operator.min_hold_s=0.5", "control.query_timeout_s=2.0",
                'control.expert_budget="1s"']
    proc = start_human_run(run_dir, endpoint, run_id, free_port(), actors=1, steps=6000, operator=operator)
    try:
        with person_page(tmp_path, run_dir, proc) as page:
            for flight in range(10):
                page.wait_for_function(f"document.querySelector('#alert.on') || {COST_CARD}.budgetLeft === '0'",
                                       timeout=60_000)
                live = page.evaluate(COST_CARD)
                log.info("before flight %d the page shows %s", flight + 1, live)
                assert int(live["budgetLeft"]) == max(50 - int(live["flown"]), 0) and live["budgetSteps"] == "50"
                if live["budgetLeft"] == "0":
                    break
                page.keyboard.down("ArrowUp")
                page.wait_for_function("document.body.dataset.flying !== '-1'", timeout=10_000)
                time.sleep(0.4)
                page.keyboard.up("ArrowUp")
                page.wait_for_function("document.body.dataset.flying === '-1'", timeout=60_000)
            assert live["budgetLeft"] == "0"
            out, _ = proc.communicate(timeout=600)
            shown, text = page.evaluate(COST_CARD), page.inner_text("#cost")
        assert proc.returncode == 0, out
    finally:
        reap_group(proc)
    summary = json.loads((run_dir / "summary.json").read_text())
    h = summary["human_cost"]
    flown = h["run"]["flown"]
    assert int(shown["flown"]) == flown == summary["steps_by_source"]["human"] >= 50
    assert int(shown["handovers"]) == h["run"]["handovers"] >= flight >= 1
    assert int(shown["attended"]) == h["run"]["attended"] > flown and h["reaction_from"] == "the page's response latency p50"
    assert (shown["budgetSteps"], shown["budgetLeft"], h["expert_budget"]["steps"]) == ("50", "0", 50)
    assert f"{flown:,} steps" in text and f"{h['run']['attended']:,} steps" in text and "spent: all 50 steps" in text
