"""The operator page's server against hostile and broken clients, over a real router, without a browser:
raw WebSocket clients send what a page never would, and every long-lived thread of the backend is killed
once to see that its death is not silent."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time

import pytest
import websockets.exceptions
import websockets.sync.client
from operator_rig import HANDSHAKE, NO_KEYS, masked_text_frame, operator_rig, raw_status, stalled_peer

from expert_service.dataset import load_dataset
from protocol.bus import Inbox
from protocol.codec import encode
from protocol.guard import DEATHS, THREAD_DIED_EXIT
from protocol.messages import Metrics
from protocol.operator import OperatorState
from protocol.transport import guarded_subscriber


def origin(rig) -> str:
    return rig.url.split("?")[0].rstrip("/")


def connect(rig, **kw):
    ws_url = origin(rig).replace("http://", "ws://") + "/ws"
    return websockets.sync.client.connect(ws_url, origin=kw.pop("origin", origin(rig)), **kw)


def received(ws, kind: str, timeout: float = 5.0) -> dict:
    """The next message of type ``kind`` the server sends this client."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        raw = ws.recv(timeout=max(deadline - time.monotonic(), 0.01))
        if isinstance(raw, str) and json.loads(raw)["type"] == kind:
            return json.loads(raw)
    raise AssertionError(f"no {kind} message within {timeout} s")


def states_on_the_bus(rig) -> list[OperatorState]:
    states: list[OperatorState] = []
    guarded_subscriber(rig.sessions[-1], rig.keys.operator_state, Inbox(OperatorState, states.append).on)
    return states


def eventually(condition, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return condition()


@pytest.mark.parametrize("actor", [-5, 10**30, 2**63, True, 1.0, "0", None])
def test_a_bad_watch_is_dropped_and_the_operator_state_keeps_flowing(endpoint, run_id, tmp_path, actor):
    with operator_rig(endpoint, run_id, tmp_path, ["operator.state_every_s=0.1"]) as rig:
        states = states_on_the_bus(rig)
        with connect(rig) as ws:
            received(ws, "hello")
            ws.send(json.dumps({"type": "watch", "actor": actor}))
            ws.send(json.dumps({"type": "watch", "actor": 3}))
            assert received(ws, "status")
            assert eventually(lambda: rig.backend.operator.watch_choice == 3)
            seen = len(states)
            assert eventually(lambda: len(states) >= seen + 2)       # re-published every 0.1 s, still
        assert rig.backend.page.dropped == 1 and rig.backend.protocol_errors == 1
        assert rig.backend.metrics()["page_dropped"] == 1
        assert rig.deaths == [] and all(-1 <= s.watch <= 1 << 20 for s in states)


def test_keys_lists_a_page_never_sends_are_dropped(endpoint, run_id, tmp_path):
    with operator_rig(endpoint, run_id, tmp_path) as rig:
        with connect(rig) as ws:
            received(ws, "hello")
            for keys in (["ArrowUp"] * 17, ["ArrowUp", 7], ["x" * 33], "ArrowUp", None):
                ws.send(json.dumps({"type": "keys", "keys": keys}))
            for message in ("not json", b'{"type": "keys", "keys": []}', "[1, 2]", '{"type": "fly"}'):
                ws.send(message)
            ws.send(json.dumps({"type": "keys", "keys": ["ArrowUp"]}))
            assert eventually(lambda: rig.backend.operator.held == {"up"})
            assert rig.backend.page.dropped == 9
        assert rig.deaths == []


def test_an_over_size_frame_is_counted_and_closes_only_its_connection(endpoint, run_id, tmp_path):
    with operator_rig(endpoint, run_id, tmp_path) as rig:
        with connect(rig) as ws:
            received(ws, "hello")
            ws.send(json.dumps({"type": "keys", "keys": ["ArrowUp"] * 10_000}))
            with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
                while True:
                    ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1009
        assert eventually(lambda: rig.backend.page.dropped == 1)
        with connect(rig) as ws:
            assert received(ws, "hello")
            ws.send(NO_KEYS)
            assert received(ws, "status")


def test_killing_the_operator_state_thread_fails_the_role(endpoint, run_id, tmp_path, monkeypatch):
    with operator_rig(endpoint, run_id, tmp_path) as rig:
        before = DEATHS["operator-state"]
        monkeypatch.setattr(rig.backend.operator, "state", lambda: 1 / 0)
        assert eventually(lambda: rig.deaths)
        assert rig.deaths == ["thread operator-state died: ZeroDivisionError: division by zero"]
        assert DEATHS["operator-state"] == before + 1


def test_a_subscriber_handler_that_raises_fails_the_role(endpoint, run_id, tmp_path, monkeypatch):
    """The backend's own subscribers (the actors' views, episodes and metrics) run guarded on Zenoh's thread:
    a raise there is counted and fails the expert, it does not die silently and leave the page stale."""
    with operator_rig(endpoint, run_id, tmp_path) as rig:
        key = rig.keys.metrics_all
        before = DEATHS[key]
        monkeypatch.setattr(rig.backend.cost, "on_actor_metrics", lambda *_: 1 / 0)
        rig.sessions[-1].put(rig.keys.metrics("actor", 0), encode(Metrics(role="actor", id="0", values={})))
        assert eventually(lambda: rig.deaths)
        assert rig.deaths == [f"subscriber {key} died: ZeroDivisionError: division by zero"]
        assert DEATHS[key] == before + 1


def test_killing_the_page_server_thread_fails_the_role(endpoint, run_id, tmp_path):
    with operator_rig(endpoint, run_id, tmp_path) as rig:
        page = rig.backend.page
        page._loop.call_soon_threadsafe(lambda: [task.cancel() for task in asyncio.all_tasks(page._loop)])
        assert eventually(lambda: rig.deaths)
        assert rig.deaths[0].startswith("thread operator-page died: CancelledError")


def test_a_dead_guarded_thread_ends_its_process_with_the_thread_died_code():
    script = ("import time\nfrom protocol.guard import guarded_thread\n"
              "guarded_thread('worker', lambda: 1 / 0).start()\ntime.sleep(30)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == THREAD_DIED_EXIT
    assert "thread worker died" in done.stderr and "ZeroDivisionError" in done.stderr


def test_a_page_or_websocket_for_another_host_name_is_refused(endpoint, run_id, tmp_path):
    """DNS rebinding: a site whose name now resolves to 127.0.0.1 sends its own name as Host and as Origin."""
    with operator_rig(endpoint, run_id, tmp_path) as rig:
        port = rig.backend.page.port
        for host in (f"evil.example:{port}", f"127.0.0.1.evil.example:{port}", f"127.0.0.1:{port + 1}", ""):
            assert raw_status(port, "/", host) == 403
            assert raw_status(port, "/ws", host, HANDSHAKE.format(host=host)) == 403
        for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"LOCALHOST:{port}"):
            assert raw_status(port, "/", host) == 200
            assert raw_status(port, "/ws", host, HANDSHAKE.format(host=host)) == 101
        assert rig.backend.page.refused == 8


def test_deeply_nested_json_is_counted_and_dropped_and_the_connection_stays(endpoint, run_id, tmp_path):
    with operator_rig(endpoint, run_id, tmp_path) as rig:
        with connect(rig) as ws:
            received(ws, "hello")
            nested = "[" * 8000 + "]" * 8000
            assert len(nested) < 16 * 1024
            ws.send(nested)
            ws.send('{"type": "keys", "keys": ' + nested + "}")
            ws.send(json.dumps({"type": "keys", "keys": ["ArrowUp"]}))
            assert eventually(lambda: rig.backend.operator.held == {"up"})
            assert received(ws, "status")
        assert rig.backend.page.dropped == 2 and rig.deaths == []


def test_a_live_peer_that_stops_reading_does_not_hold_up_the_page_that_replaces_it(endpoint, run_id, tmp_path):
    with operator_rig(endpoint, run_id, tmp_path) as rig:
        with stalled_peer(rig.backend.page.port) as stalled:
            stalled.sendall(masked_text_frame(NO_KEYS))                  # it is the page now, and never reads
            assert eventually(lambda: rig.backend.operator.beat is not None)
            with connect(rig) as ws:          # the stalled peer never answers the close: it holds 10 s
                assert received(ws, "hello", timeout=5)
                up = json.dumps({"type": "keys", "keys": ["ArrowUp"]})
                ws.send(up)
                assert received(ws, "status", timeout=2)
                # sent again while waiting, as a page's heartbeat does: one message's keys last only the lease
                assert eventually(lambda: ws.send(up) or rig.backend.operator.held == {"up"}, timeout=5)


def test_an_actor_that_reports_metrics_is_watched_and_space_claims_it(endpoint, run_id, tmp_path):
    with operator_rig(endpoint, run_id, tmp_path) as rig:
        states = states_on_the_bus(rig)
        rig.sessions[-1].put(rig.keys.metrics("actor", 3), encode(Metrics(role="actor", id="3", values={})))
        with connect(rig) as ws:
            received(ws, "hello")
            ws.send(NO_KEYS)
            assert eventually(lambda: received(ws, "status")["watch"] == 3)
            ws.send(json.dumps({"type": "keys", "keys": [" "]}))
            assert eventually(lambda: states and states[-1].claim == 3)


def test_the_recording_says_the_agent_answered_when_the_fallback_is_the_agent(endpoint, run_id, tmp_path):
    with operator_rig(endpoint, run_id, tmp_path) as rig:       # no page: every request falls back at once
        actor = rig.actor(0, lambda step: (1.0, 0.5), steps=5)
        actor.start()
        actor.join(30)
        assert actor.error is None and actor.sources() == ["agent"] * 5
    data = load_dataset(rig.recorder_path)
    assert list(data.source) == ["agent"] * 5 and not data.intervene.any()
    assert rig.backend.operator.stats()["fallbacks"] == {"agent": 5}


def test_a_client_that_sends_only_garbage_never_displaces_the_page(endpoint, run_id, tmp_path):
    with operator_rig(endpoint, run_id, tmp_path) as rig:
        with connect(rig) as page:
            received(page, "hello")
            page.send(NO_KEYS)
            assert received(page, "status")
            with connect(rig) as hostile:
                received(hostile, "hello")
                for message in ("not json", b"\x00\x01", json.dumps({"type": "watch", "actor": True})):
                    hostile.send(message)
                assert eventually(lambda: rig.backend.page.dropped == 3)
                assert received(page, "status")
                with pytest.raises(TimeoutError):
                    while True:
                        assert json.loads(hostile.recv(timeout=0.5))["type"] != "status"
