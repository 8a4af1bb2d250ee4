"""A real operator setup on loopback for tests and the benchmark: router, human backend, page, Chromium.

The actor side is a real LunarLander env stepped through Guidance, a real ExpertClient and a real
OperatorLink; only b and λ are scripted (the Q-network's uncertainty), so a test decides when the
agent asks for help.
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NamedTuple

import gymnasium as gym
import zenoh
from browser import find_chromium

from actors.expert_client import ExpertClient
from actors.guidance import Guidance
from actors.operator_link import OperatorLink
from expert_service.dataset import AnswerRecorder
from expert_service.human import HumanBackend
from expert_service.service import ExpertService
from protocol.config import load_config
from protocol.keys import Keys
from protocol.messages import InterventionRequest
from protocol.transport import ZenohBus, session_config, wait_alive

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
                 "--disable-backgrounding-occluded-windows"]
"""Headless Chromium as a person's foreground tab: a page not in front has its timers (the heartbeat)
throttled to once a second."""
AGENT_ACTION = 1


class Rig:
    def __init__(self, endpoint: str, run_id: str, run_dir: Path, overrides: list[str]) -> None:
        self.endpoint, self.keys, self.run_dir = endpoint, Keys(run_id), run_dir
        self.cfg = load_config(None, ['operator.http="127.0.0.1:0"', *overrides])
        self.sessions: list[zenoh.Session] = []
        self.router = self.client(mode="router")
        self.deaths: list[str] = []
        """What each thread of the backend that died said (in a role, the expert would exit)."""
        self.backend = HumanBackend(self.cfg, self.client(), self.keys, "0", seed=0, on_death=self.deaths.append)
        self.recorder_path = run_dir / "expert" / "0.msgpack"
        self.buses = [ZenohBus(self.sessions[-1])]
        self.service = ExpertService(self.buses[0], self.keys, self.backend, "0", AnswerRecorder(self.recorder_path))
        self.url = self.backend.start()
        self.actors: list[ScriptedActor] = []

    def client(self, mode: str = "client") -> zenoh.Session:
        conf = session_config(mode, listen=[self.endpoint]) if mode == "router" else session_config(
            mode, connect=[self.endpoint])
        self.sessions.append(zenoh.open(conf))
        return self.sessions[-1]

    def actor(self, actor_id: int, script: Callable[[int], tuple[float, float]], steps: int) -> ScriptedActor:
        session = self.client()
        assert wait_alive(session, self.keys.alive("expert", "0"), timeout=10)
        self.buses.append(ZenohBus(session))
        actor = ScriptedActor(self.buses[-1], self.keys, actor_id, script, steps)
        self.actors.append(actor)
        return actor

    def close(self) -> None:
        for actor in self.actors:
            actor.stop.set()
        for actor in self.actors:
            actor.join(10)
            actor.close()
        self.service.close()
        self.backend.close()
        for bus in self.buses:
            bus.close()
        for session in reversed(self.sessions):
            session.close()


class Step(NamedTuple):
    action: int
    source: str


class ScriptedActor(threading.Thread):
    """Steps LunarLander as an actor would: ``script(step) -> (b, λ)``; the agent's action is always 1."""

    def __init__(self, bus: ZenohBus, keys: Keys, actor_id: int,
                 script: Callable[[int], tuple[float, float]], steps: int) -> None:
        super().__init__(daemon=True)
        self.actor_id, self.script, self.steps = actor_id, script, steps
        self.env = gym.make("LunarLander-v3")
        self.client = ExpertClient(bus, keys.expert_act, timeout_s=1.0, n_actions=4)
        self.guidance = Guidance(self.client.ask, time.monotonic, time.sleep, actor_id=actor_id)
        self.link = OperatorLink(bus, keys, actor_id, self.env, "LunarLander-v3", time.monotonic,
                                 [self.guidance.on_operator_state])
        self.decisions: list[tuple[float, Step]] = []
        self.stop = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            obs, _ = self.env.reset(seed=self.actor_id)
            episode, t, ret = 0, 0, 0.0
            for step in range(self.steps):
                if self.stop.is_set():
                    return
                b, lam = self.script(step)
                reply = self.guidance.decide(InterventionRequest(
                    actor_id=self.actor_id, episode=episode, step=t, obs=obs, agent_action=AGENT_ACTION, b=b, lam=lam,
                    held=False, n_actions=4), b >= lam)
                decision = Step(reply.action, reply.source) if reply is not None else Step(AGENT_ACTION, "agent")
                self.decisions.append((time.monotonic(), decision))
                obs, reward, terminated, truncated, _ = self.env.step(decision.action)
                ret += float(reward)
                t += 1
                self.link.publish(episode, t, obs, b, lam, decision.source, decision.action, float(reward), ret)
                if terminated or truncated:
                    obs, _ = self.env.reset()
                    episode, t, ret = episode + 1, 0, 0.0
                if decision.source == "agent":
                    time.sleep(0.005)
        except BaseException as exc:  # surfaced by the test that joins this thread
            self.error = exc

    def sources(self) -> list[str]:
        return [d.source for _, d in self.decisions]

    def close(self) -> None:
        self.link.close()
        self.env.close()


@contextlib.contextmanager
def operator_rig(endpoint: str, run_id: str, run_dir: Path, overrides: list[str] = ()) -> Iterator[Rig]:
    rig = Rig(endpoint, run_id, run_dir, list(overrides))
    try:
        yield rig
    finally:
        rig.close()


@contextlib.contextmanager
def chromium(user_data_dir: Path) -> Iterator:
    """A fresh headless Chromium context, of the browser :func:`browser.find_chromium` finds (``BrowserMissing``
    when there is none)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        executable = find_chromium(Path(p.chromium.executable_path))
        context = p.chromium.launch_persistent_context(
            str(user_data_dir), executable_path=executable, headless=True, args=CHROMIUM_ARGS,
            viewport={"width": 1320, "height": 900})
        try:
            yield context
        finally:
            context.close()


NO_KEYS = json.dumps({"type": "keys", "keys": []})
"""The page's heartbeat with no key held: the first message that makes a connection the live page."""
HANDSHAKE = ("Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
             "Sec-WebSocket-Version: 13\r\nOrigin: http://{host}\r\n")
"""The headers of a WebSocket handshake, for requests written byte by byte."""


def raw_status(port: int, path: str, host: str, extra: str = "") -> int:
    """The HTTP status of one request to the page's server, sent byte by byte: any Host and headers."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        sock.sendall(f"GET {path} HTTP/1.1\r\nHost: {host}\r\n{extra}\r\n".encode())
        return int(sock.recv(4096).split(b" ", 2)[1])


@contextlib.contextmanager
def stalled_peer(port: int) -> Iterator[socket.socket]:
    """A WebSocket client that completes its handshake and then never reads."""
    host = f"127.0.0.1:{port}"
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        sock.sendall(f"GET /ws HTTP/1.1\r\nHost: {host}\r\n{HANDSHAKE.format(host=host)}\r\n".encode())
        assert sock.recv(12) == b"HTTP/1.1 101"
        yield sock


def masked_text_frame(text: str) -> bytes:
    """One client → server WebSocket text frame (RFC 6455: a client masks its frames), short payload."""
    payload, mask = text.encode(), b"\x01\x02\x03\x04"
    assert len(payload) < 126
    return bytes([0x81, 0x80 | len(payload)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
