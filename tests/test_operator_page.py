"""The human backend and its page in real headless Chromium, over a real Zenoh router.

Chromium is the one tests/browser.py finds (``make test`` installs one where there is none).
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time

import pytest
import websockets.sync.client
from operator_rig import chromium, operator_rig
from websockets.exceptions import InvalidStatus

from expert_service.dataset import load_dataset
from protocol.codec import encode
from protocol.messages import Metrics

pytestmark = pytest.mark.system

ASKS_ONCE = lambda step: (1.0, 0.5) if step == 0 else (0.1, 0.5)  # noqa: E731  b ≥ λ at step 0 only

log = logging.getLogger(__name__)


def wait_until(predicate, timeout=20.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def open_page(browser, url):
    page = browser.new_page()
    page.goto(url)
    page.wait_for_selector("#conn:text('connected')")
    return page


def test_the_person_flies_with_arrow_up_then_no_key_is_their_no_op_and_control_returns(endpoint, run_id, tmp_path):
    with operator_rig(endpoint, run_id, tmp_path, ["operator.min_hold_s=2.0", "operator.offer_timeout_s=20.0"]) as rig, \
            chromium(tmp_path / "profile") as browser:
        page = open_page(browser, rig.url)
        actor = rig.actor(0, ASKS_ONCE, steps=400)
        actor.start()
        page.wait_for_selector("#alert.on")
        assert page.locator("#alert").get_attribute("data-actor") == "0"
        page.keyboard.down("ArrowUp")
        time.sleep(0.6)
        page.keyboard.up("ArrowUp")
        wait_until(lambda: actor.sources()[-1:] == ["agent"] and "human" in actor.sources(), what="control back")
        assert page.evaluate("document.body.dataset.beeps") == "1"
        assert rig.backend.operator.ends == {"b < lambda": 1}
        actor.stop.set()
        actor.join(10)
        assert actor.error is None
    decisions = [d for _, d in actor.decisions]
    flown = [d for d in decisions if d.source == "human"]
    actions = [d.action for d in flown]
    first_noop = actions.index(0)
    assert first_noop >= 10 and set(actions[:first_noop]) == {2}     # ArrowUp held: the main engine
    assert set(actions[first_noop:]) == {0} and len(actions) - first_noop >= 20   # then the person's no-op
    start = next(i for i, d in enumerate(decisions) if d.source == "human")
    assert all(d.source == "human" for d in decisions[start:start + len(flown)])  # one unbroken hold
    assert all(d.source == "agent" and d.action == 1 for d in decisions[start + len(flown):])
    data = load_dataset(rig.recorder_path)
    human = data.source == "human"
    assert list(data.action[human & data.intervene]) == actions
    assert (data.latency_s[human & data.intervene][0] > 0) and (data.latency_s[human & data.intervene][1:] == 0).all()


def test_the_fallback_answers_when_the_page_does_nothing(endpoint, run_id, tmp_path):
    overrides = ['operator.fallback="heuristic"', "operator.offer_timeout_s=0.5"]
    with operator_rig(endpoint, run_id, tmp_path, overrides) as rig, chromium(tmp_path / "profile") as browser:
        page = open_page(browser, rig.url)
        actor = rig.actor(0, lambda step: (1.0, 0.5) if step < 3 else (0.1, 0.5), steps=3)
        actor.start()
        page.wait_for_selector("#alert.on")
        actor.join(20)
        assert actor.error is None
        assert actor.sources() == ["heuristic"] * 3
        assert actor.guidance.waits >= 3 * 10                  # each request waited for the person first
        assert rig.backend.operator.stats()["fallbacks"] == {"heuristic": 3}
    data = load_dataset(rig.recorder_path)
    assert list(data.source) == ["heuristic"] * 3 and (data.latency_s >= 0.5).all()


def test_two_actors_asking_at_once_are_queued_most_uncertain_first(endpoint, run_id, tmp_path):
    with operator_rig(endpoint, run_id, tmp_path, ["operator.offer_timeout_s=5.0"]) as rig, \
            chromium(tmp_path / "profile") as browser:
        page = open_page(browser, rig.url)
        calm = rig.actor(0, lambda step: (0.6, 0.5) if step == 0 else (0.1, 0.5), steps=60)
        worried = rig.actor(1, lambda step: (2.5, 0.5) if step == 0 else (0.1, 0.5), steps=60)
        calm.start()
        worried.start()
        page.wait_for_function("document.querySelectorAll('#queue li').length === 2")
        assert page.locator("#alert").get_attribute("data-actor") == "1"
        assert page.locator("#queue li").first.inner_text().startswith("actor 1")
        page.keyboard.down("ArrowUp")
        wait_until(lambda: "human" in worried.sources(), what="the person flies actor 1")
        page.keyboard.up("ArrowUp")
        assert calm.sources() == []                          # actor 0 still waits for its turn
        for actor in (calm, worried):
            actor.join(30)
            assert actor.error is None
        assert calm.sources()[0] in ("human", "agent") and worried.sources()[0] == "human"


@contextlib.contextmanager
def in_flight(endpoint, run_id, tmp_path, steps: int):
    """A page whose person took an asking actor with ArrowUp held, ``steps`` steps into the flight."""
    with operator_rig(endpoint, run_id, tmp_path, ["operator.min_hold_s=30", "operator.offer_timeout_s=30"]) as rig, \
            chromium(tmp_path / "profile") as browser:
        page = open_page(browser, rig.url)
        actor = rig.actor(0, ASKS_ONCE, steps=100_000)
        actor.start()
        page.wait_for_selector("#alert.on")
        page.keyboard.down("ArrowUp")
        wait_until(lambda: actor.sources().count("human") >= steps, what=f"{steps} human steps")
        yield rig, page, actor


def test_closing_the_page_mid_flight_hands_control_back(endpoint, run_id, tmp_path):
    with in_flight(endpoint, run_id, tmp_path, steps=25) as (rig, page, actor):
        closed = time.monotonic()
        page.close()
        wait_until(lambda: actor.sources()[-1:] == ["agent"], what="control back to the agent")
        back = next(t for t, d in reversed(actor.decisions) if d.source == "human")
        log.info(f"last human step {1000 * (back - closed):.0f} ms after the page closed")
        ends = rig.backend.operator.ends        # a closing tab is hidden first, then its socket goes
        assert sum(ends.values()) == 1 and set(ends) <= {"hidden", "lease"} and rig.backend.operator.flying == -1
        assert all(d.source == "agent" for t, d in actor.decisions if t > back)


def test_the_websocket_needs_the_token_off_loopback(endpoint, run_id, tmp_path):
    port_free = "0.0.0.0:0"
    with operator_rig(endpoint, run_id, tmp_path, [f'operator.http="{port_free}"']) as rig, \
            chromium(tmp_path / "profile") as browser:
        token = rig.backend.page.token
        assert token and f"?token={token}" in rig.url
        base = rig.url.split("?")[0]
        ws_url = base.replace("http://", "ws://") + "ws"
        for url in (ws_url, f"{ws_url}?token=wrong"):
            with pytest.raises(InvalidStatus, match="403"):
                websockets.sync.client.connect(url, origin=base.rstrip("/"))
        with pytest.raises(InvalidStatus, match="403"):                  # the right token, a foreign origin
            websockets.sync.client.connect(f"{ws_url}?token={token}", origin="http://evil.example")
        page = browser.new_page()
        assert page.goto(base).status == 403
        open_page(browser, rig.url)
        with websockets.sync.client.connect(f"{ws_url}?token={token}", origin=base.rstrip("/")) as ws:
            assert json.loads(ws.recv())["type"] == "hello"
        assert rig.backend.page.refused == 4


def test_the_page_says_when_its_data_is_stale_and_recovers(endpoint, run_id, tmp_path, monkeypatch):
    with operator_rig(endpoint, run_id, tmp_path) as rig, chromium(tmp_path / "profile") as browser:
        page = open_page(browser, rig.url)
        status, frozen = rig.backend.status, threading.Event()

        def freezes_the_server_once():
            if not frozen.is_set():
                frozen.set()
                time.sleep(3.0)                # on the server's loop: nothing goes out meanwhile
            return status()

        monkeypatch.setattr(rig.backend, "status", freezes_the_server_once)
        page.wait_for_selector("#conn.stale", timeout=10_000)
        assert "stale" in page.inner_text("#conn")
        page.wait_for_selector("#conn.live", timeout=10_000)


def test_a_replaced_page_says_so_and_waits_for_the_person_instead_of_fighting(endpoint, run_id, tmp_path):
    with operator_rig(endpoint, run_id, tmp_path) as rig, chromium(tmp_path / "profile") as browser:
        first = open_page(browser, rig.url)
        second = open_page(browser, rig.url)
        first.wait_for_selector("#replaced.on")
        assert "Another page took over" in first.inner_text("#replaced")
        time.sleep(3.0)                      # a page that reconnected by itself would have taken over again
        assert first.locator("#replaced.on").count() == 1 and first.inner_text("#conn") == "replaced"
        assert second.locator("#conn.live").count() == 1 and second.locator("#replaced.on").count() == 0
        first.click("#take-back")
        first.wait_for_selector("#conn.live")
        second.wait_for_selector("#replaced.on")
        time.sleep(2.0)
        assert first.locator("#conn.live").count() == 1 and second.inner_text("#conn") == "replaced"


def test_a_first_time_person_sees_plain_words_one_lit_key_row_and_an_alert_they_cannot_miss(endpoint, run_id,
                                                                                            tmp_path):
    with operator_rig(endpoint, run_id, tmp_path, ["operator.min_hold_s=30", "operator.offer_timeout_s=30"]) as rig, \
            chromium(tmp_path / "profile") as browser:
        page = browser.new_page()
        failed = []
        page.on("response", lambda r: r.status >= 400 and failed.append(r.url))
        page.goto(rig.url)
        page.wait_for_selector("#conn.live")
        rig.sessions[-1].put(rig.keys.metrics("learner", 0), encode(Metrics(role="learner", id="0", values={
            "env_steps": 10.0, "last_eval": 0.0, "evaluations": 0.0})))
        page.wait_for_function("document.getElementById('stats').innerText.includes('none yet')")
        assert "lease" in page.inner_text("#lease-text") and "stuck" in page.inner_text("#lease-text")
        assert "how unsure the agent is" in page.inner_text(".meter")
        assert page.locator("#queue li").count() == 0 and page.is_visible("#queue-empty")
        actor = rig.actor(0, ASKS_ONCE, steps=100_000)
        actor.start()
        page.wait_for_selector("#alert.on")
        box, viewport = page.locator("#alert").bounding_box(), page.viewport_size
        assert box["y"] < 60 and box["width"] == viewport["width"] and box["height"] >= 60   # across the top
        assert "asks for you" in page.title() and not page.is_visible("#queue-empty")
        lit = "[...document.querySelectorAll('#keymap tr.active')].map((r) => r.dataset.keys)"
        page.keyboard.down("ArrowLeft")
        page.wait_for_function(f"{lit}.length > 0")
        assert page.evaluate(lit) == ["left"]
        page.keyboard.down("ArrowUp")
        page.wait_for_function(f"{lit}[0] === 'left+up'")
        assert page.evaluate(lit) == ["left+up"]
        page.keyboard.up("ArrowLeft")
        page.keyboard.up("ArrowUp")
        page.wait_for_function(f"{lit}[0] === '(none)'")
        assert page.evaluate(lit) == ["(none)"]
        actor.stop.set()
        page.reload()
        page.wait_for_selector("#conn.live")
    assert failed == []


def test_a_frozen_page_loses_its_flight_and_one_that_wakes_up_is_counted_as_live(endpoint, run_id, tmp_path):
    with in_flight(endpoint, run_id, tmp_path, steps=10) as (rig, page, actor):
        page.evaluate("""() => setTimeout(() => {                 // the tab's script hangs for 3 s
            const start = performance.now();
            while (performance.now() - start < 3000) {}
        }, 0)""")
        wait_until(lambda: rig.backend.operator.flying == -1, what="the frozen page loses the actor")
        assert rig.backend.operator.ends == {"lease": 1} and rig.backend.operator.held == frozenset()
        wait_until(lambda: actor.sources()[-1] == "agent", what="the agent flies")
        wait_until(lambda: rig.backend.operator.stats()["lease_ends_live"] == 1, what="the page heard again")
        page.wait_for_selector("#stats [data-key=lease_ends_live] dd:text-is('1')")     # the page says so too
        page.keyboard.up("ArrowUp")


def test_hiding_the_tab_gives_the_actor_back_at_once(endpoint, run_id, tmp_path):
    with in_flight(endpoint, run_id, tmp_path, steps=10) as (rig, page, actor):
        page.evaluate("""() => {
            Object.defineProperty(document, "hidden", {value: true, configurable: true});
            Object.defineProperty(document, "visibilityState", {value: "hidden", configurable: true});
            document.dispatchEvent(new Event("visibilitychange"));
        }""")
        wait_until(lambda: rig.backend.operator.flying == -1, what="the hidden page gives the actor back")
        assert rig.backend.operator.ends == {"hidden": 1}
        page.wait_for_selector("#control:text('hidden')")
        page.keyboard.up("ArrowUp")
