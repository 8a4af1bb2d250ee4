"""A real ``udwer run --expert human`` with the person's page in headless Chromium while other clients send
what no page would: non-JSON, binary frames, deeply nested JSON, out-of-range and boolean ``watch``, a
10,000-item ``keys`` list (over the size limit) and an over-long one under it, a spoofed Host, a peer that
never reads and one that takes the page over and then stalls. The operator state keeps reaching the bus,
the page takes control back and flies, and the summary counts what was refused."""

from __future__ import annotations

import json
import time

import pytest
import websockets.sync.client
import zenoh
from conftest import leftover_children, reap_group
from operator_rig import HANDSHAKE, NO_KEYS, chromium, masked_text_frame, raw_status, stalled_peer
from test_operator_run import fly, free_port, start_human_run, wait_for_file
from websockets.exceptions import ConnectionClosed

from protocol.bus import Inbox
from protocol.keys import Keys
from protocol.operator import OperatorState
from protocol.transport import guarded_subscriber, session_config

pytestmark = pytest.mark.system

OPERATOR = ['operator.fallback="heuristic"', "operator.offer_timeout_s=2.0", "operator.min_hold_s=0.5",
            "control.query_timeout_s=2.0"]
NESTED = "[" * 8000 + "]" * 8000
MALFORMED = (["not json"] * 40 + [b"\x00\x01binary"] * 40 + [NESTED] * 10
             + [json.dumps({"type": "watch", "actor": a}) for a in (-5, 10**30, 2**63, True)] * 10
             + [json.dumps({"type": "keys", "keys": ["ArrowUp"] * 17})] * 10)
OVER_SIZE = 3
SPOOFED = 3


def send_the_mix(port: int) -> None:
    """Every bad message on one connection (which never becomes the page), then the over-size frames (each
    closes its own connection), then requests naming another host (page and WebSocket)."""
    base = f"127.0.0.1:{port}"
    with websockets.sync.client.connect(f"ws://{base}/ws", origin=f"http://{base}") as ws:
        for message in MALFORMED:
            ws.send(message)
    for _ in range(OVER_SIZE):
        with websockets.sync.client.connect(f"ws://{base}/ws", origin=f"http://{base}") as ws:
            ws.send(json.dumps({"type": "keys", "keys": ["ArrowUp"] * 10_000}))
            with pytest.raises(ConnectionClosed):
                while True:
                    ws.recv(timeout=10)
    for _ in range(SPOOFED):
        host = f"evil.example:{port}"
        assert raw_status(port, "/", host) == 403
        assert raw_status(port, "/ws", host, HANDSHAKE.format(host=host)) == 403


def test_the_page_holds_against_a_bad_message_mix_during_a_real_run(tmp_path, endpoint, run_id):
    """The browser is up before the run starts: the fallback answers at once while no page is live, and a
    loaded machine's Chromium start had let a shorter run end before the page could load."""
    run_dir, port = tmp_path / "run", free_port()
    with chromium(tmp_path / "profile") as browser:
        proc = start_human_run(run_dir, endpoint, run_id, port, actors=1, steps=20_000, operator=OPERATOR)
        try:
            url = wait_for_file(run_dir / "expert" / "0.url", proc)
            states: list[tuple[float, OperatorState]] = []
            with zenoh.open(session_config("client", connect=[endpoint])) as bus:
                guarded_subscriber(bus, Keys(run_id).operator_state,
                                   Inbox(OperatorState, lambda s: states.append((time.monotonic(), s))).on)
                page = browser.new_page()
                page.goto(url)
                page.wait_for_selector("#conn.live", timeout=60_000)
                with stalled_peer(port):                                    # never reads, never sends
                    send_the_mix(port)
                mixed = time.monotonic()
                page.wait_for_timeout(1500)
                assert page.locator("#conn.live").count() == 1               # the page was never displaced
                assert [s for t, s in states if t > mixed + 1.0 and s.present], "no operator state after the mix"

                with stalled_peer(port) as stalled:                          # takes the page over, then stalls
                    stalled.sendall(masked_text_frame(NO_KEYS))
                    page.wait_for_selector("#replaced.on", timeout=10_000)
                    page.click("#take-back")
                    page.wait_for_selector("#conn.live", timeout=5_000)     # at once, not after the stalled close
                    fly(page, 0.5)
                    page.keyboard.up("ArrowUp")
                    page.wait_for_function("document.body.dataset.flying === '-1'", timeout=60_000)
                page.close()
            out, _ = proc.communicate(timeout=600)
            assert proc.returncode == 0, out
            assert leftover_children(run_dir) == []
        finally:
            reap_group(proc)

    summary = json.loads((run_dir / "summary.json").read_text())
    e = summary["expert"]
    assert summary["status"] == "ok" and summary["thread_deaths"] == 0 and summary["restarts"] == 0
    assert e["page_dropped"] == len(MALFORMED) + OVER_SIZE and e["page_refused"] == 2 * SPOOFED
    assert summary["protocol_errors"] >= e["page_dropped"] and e["human_answers"] > 0
    assert f"{e['page_dropped']} messages dropped" in out

