"""The "human" expert backend: a person at the operator page answers the intervention requests.

Wires an :class:`~expert_service.operator.Operator` to the bus and to the page: it publishes the
OperatorState, reads the actors' views, episode summaries and metrics, and serves the page.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from expert_service.backends import Answer, make_expert
from expert_service.keymaps import keymap_for
from expert_service.operator import PAGE_GONE_S, Operator
from expert_service.panel import Panel
from expert_service.person_cost import PersonCost
from expert_service.web import OperatorPage
from protocol.bus import Inbox
from protocol.codec import ProtocolError, encode
from protocol.config import Config
from protocol.envs import env_facts
from protocol.guard import OnDeath, exit_role, guarded_thread
from protocol.keys import Keys
from protocol.messages import EpisodeSummary, InterventionRequest, Metrics
from protocol.operator import ActorView, OperatorState
from protocol.transport import guarded_subscriber

log = logging.getLogger(__name__)

STATE_POLL_S = 0.02
END_NAMES = {"b < lambda": "b_below_lambda", "released": "released", "hidden": "hidden", "lease": "lease"}
"""Why a person's control ended, as a metric's name: ``ended_<name>``."""
MAX_KEYS = 16
"""The most keys a page's ``keys`` message may name (a person holds a few; a longer list is refused)."""
MAX_KEY_NAME = 32
WATCH = OperatorState.SCHEMA["watch"]
"""The page's ``watch`` is checked as the OperatorState that carries it to the actors will be."""


class HumanBackend:
    """Answers requests with what the person does; see :mod:`expert_service.operator` for the rules."""

    name = "human"

    def __init__(self, cfg: Config, session: zenoh.Session, keys: Keys, operator_id: str, seed: int,
                 clock: Callable[[], float] = time.monotonic, on_death: OnDeath = exit_role) -> None:
        """``on_death``: what the death of the state publisher, the page's server or a subscriber's handler
        does (by default the expert exits; see :mod:`protocol.guard`)."""
        o = cfg.operator
        self.env_id, self.operator_id, self.state_every_s = cfg.run.env_id, operator_id, o.state_every_s
        env = env_facts(cfg.run.env_id)
        self.n_actions, fps = env.n_actions, env.render_fps
        self.keymap = keymap_for(cfg.run.env_id, self.n_actions)
        fallback = None if o.fallback == "agent" else make_expert(
            o.fallback, cfg.run.env_id, cfg.expert.delay_steps, cfg.expert.wrong_rate, seed).answer
        self.operator = Operator(self.keymap, fallback, o.offer_timeout_s, o.lease_ms / 1000.0, o.min_hold_s,
                                 o.pace_hz or fps, clock)
        self.live = Panel()
        self.cost = PersonCost(cfg, fps)
        self._lock = threading.Lock()
        self.views: dict[int, dict] = {}
        self.frames: dict[int, bytes] = {}
        self.scenes: dict[int, tuple[int, dict]] = {}
        self.version = 0
        self._versions: dict[int, int] = {}
        self.session, self.keys = session, keys
        self.state_publisher = session.declare_publisher(keys.operator_state)
        self.inboxes: list[Inbox[Any]]
        self.inboxes = [Inbox(ActorView, self._on_view, key_of=lambda v: keys.view(v.actor_id)),
                        Inbox(EpisodeSummary, self._on_episode, key_of=lambda e: keys.episodes(e.actor_id)),
                        Inbox(Metrics, self._on_metrics)]
        self.subscribers = [guarded_subscriber(session, key, inbox.on, on_death) for key, inbox in
                            zip((keys.views_all, keys.episodes_all, keys.metrics_all), self.inboxes)]
        host, _, port = o.http.rpartition(":")
        self.page = OperatorPage(host.strip("[]"), int(port), self, on_death)
        self._stop = threading.Event()
        self._publisher_thread = guarded_thread("operator-state", self._publish_state, on_death)

    def start(self) -> str:
        url = self.page.start()
        self._publisher_thread.start()
        return url

    # ------------------------------------------------------------------ the actors
    def answer(self, request: InterventionRequest) -> Answer:
        answer = self.operator.answer(request)
        self._show(request.actor_id, request.episode, request.step,
                   {"obs": request.obs.tolist(), "b": request.b, "lam": request.lam})
        return answer

    def _on_episode(self, summary: EpisodeSummary) -> None:
        self.live.on_episode(summary)
        self.cost.on_episode(summary)

    def _on_metrics(self, metrics: Metrics) -> None:
        self.live.on_metrics(metrics)
        if metrics.role == "actor":
            self.cost.on_actor_metrics(metrics.id, metrics.values)
            if metrics.id.isdigit() and int(metrics.id) <= WATCH.hi:
                self.operator.actor_seen(int(metrics.id))

    def _on_view(self, view: ActorView) -> None:
        with self._lock:
            if view.scene:
                self.scenes[view.actor_id] = (view.episode, view.scene)
            self.frames[view.actor_id] = view.frame
        self._show(view.actor_id, view.episode, view.step, {
            "obs": view.obs.tolist(), "b": view.b, "lam": view.lam, "source": view.source, "action": view.action,
            "reward": view.reward, "ret": view.ret, "frame": bool(view.frame)})

    def _show(self, actor: int, episode: int, step: int, fields: dict) -> None:
        """Merge what a request or a view says about an actor, if not older than what the page has."""
        with self._lock:
            current = self.views.get(actor)
            if current is not None and (current["episode"], current["step"]) > (episode, step):
                return
            if current is None or current["episode"] != episode:
                current = {"actor": actor, "source": "agent", "action": -1, "reward": 0.0, "ret": 0.0, "frame": False}
            self.views[actor] = {**current, **fields, "episode": episode, "step": step}
            self.version += 1
            self._versions[actor] = self.version
        if actor == self.operator.state()[0]:
            self.page.notify()

    # ------------------------------------------------------------------ the page (web.Hub)
    def hello(self) -> dict:
        return {"env_id": self.env_id, "n_actions": self.n_actions, "keymap": self.keymap.describe(),
                "operator_id": self.operator_id, "lease_ms": self.operator.lease_s * 1000.0,
                "min_hold_s": self.operator.min_hold_s, "pace_hz": self.operator.pace_hz, "page_gone_s": PAGE_GONE_S}

    def status(self) -> dict:
        """The operator's state, with what the person has paid so far and what is left of the expert budget
        (``PersonCost``; the reaction allowance is their measured response latency once they answered, as
        ``summary.json`` has it)."""
        snapshot = self.operator.snapshot()
        stats = snapshot["stats"]
        p50 = stats["wait"].get("p50_ms") if stats["human_answers"] > 0 else None
        return {**snapshot, "cost": self.cost.snapshot(p50)}

    def panel(self) -> dict:
        return {**self.live.snapshot(), **self.operator.stats()}

    def view(self, after: int, scene_sent: tuple[int, int]) -> tuple[int, dict, bytes] | None:
        watch = self.operator.state()[0]
        with self._lock:
            version = self._versions.get(watch, -1)
            if watch < 0 or version <= after:
                return None
            view = dict(self.views[watch])
            frame = self.frames.get(watch, b"") if view["frame"] else b""
            episode, scene = self.scenes.get(watch, (-1, {}))
        if episode == view["episode"] and (watch, episode) != scene_sent:
            view["scene"] = scene
        return version, view, frame

    def page_message(self, message: dict, transit_s: float) -> bool:
        kind = message.get("type")
        if kind == "keys":
            keys, visible = message.get("keys"), message.get("visible", True)
            if not (isinstance(keys, list) and len(keys) <= MAX_KEYS and isinstance(visible, bool)
                    and all(isinstance(k, str) and len(k) <= MAX_KEY_NAME for k in keys)):
                return False
            self.operator.page_input(keys, transit_s, visible)
        elif kind == "watch":
            try:
                actor = WATCH.check("watch", message.get("actor"))
            except ProtocolError:
                return False
            self.operator.page_watch(actor)
        else:
            return False
        self.page.notify()
        return True

    def page_gone(self) -> None:
        self.operator.page_gone()

    # ------------------------------------------------------------------ the bus
    def _publish_state(self) -> None:
        """OperatorState on every change (checked every 20 ms) and every ``state_every_s``."""
        last, due = None, 0.0
        while not self._stop.wait(STATE_POLL_S):
            state = self.operator.state()
            now = time.monotonic()
            if state != last or now >= due:
                watch, claim, present = state
                self.state_publisher.put(encode(OperatorState(operator_id=self.operator_id, watch=watch,
                                                              claim=claim, present=present)))
                if state != last:
                    self.page.notify()
                last, due = state, now + self.state_every_s

    def metrics(self) -> dict[str, float]:
        stats = self.operator.stats()
        values = {"human_answers": stats["human_answers"], "takeovers": stats["takeovers"],
                  "lease_ends_live": stats["lease_ends_live"], "lease_lapses": stats["lease_lapses"],
                  "page_refused": self.page.refused, "page_dropped": self.page.dropped}
        values.update({f"fallback_{k}": v for k, v in stats["fallbacks"].items()})
        values.update({f"ended_{END_NAMES[k]}": v for k, v in stats["ends"].items()})
        for name in ("wait", "key_to_env", "heartbeat_gap"):
            values.update({f"{name}_{k}": v for k, v in stats[name].items()})
        return values

    @property
    def protocol_errors(self) -> int:
        """Bad messages from the bus and from the page."""
        return sum(i.errors for i in self.inboxes) + self.page.dropped + self.cost.refused

    def close(self) -> None:
        self._stop.set()
        if self._publisher_thread.is_alive():
            self._publisher_thread.join(2.0)
        self.page.close()
        for subscriber in self.subscribers:
            subscriber.undeclare()
        self.state_publisher.undeclare()
