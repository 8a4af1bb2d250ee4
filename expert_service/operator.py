"""A person as the expert: which actor they fly, when control moves, and what their keys mean.

Transport-free (times come from ``clock``); :mod:`expert_service.human` wires it to Zenoh and the page.

- A takeover request (b ≥ λ, eq. 3) is queued as an *offer*, most uncertain first (b − λ), while the
  actor waits (``wait`` replies). The person takes the head offer by pressing a mapped key; an offer not
  taken within ``offer_timeout_s`` goes to the fallback (the agent, or a program), and nothing waits on
  a person who is not there: with no page heartbeat for PAGE_GONE_S every request goes to the
  fallback at once.
- One actor is flown at a time. Its every request gets the action of the keys held now (no key: the
  env's no-op, recorded as the person's) with ``hold``; a person already holding a mapped key when an
  offer arrives takes it at once, so the actor keeps asking and steps at
  ``pace_hz``. Control returns when b < λ once ``min_hold_s`` has passed, when the person presses
  Space, when the page is hidden, or at once when the page closes.
- The lease: a page silent for longer than ``lease_s`` loses its keys at once (never a stuck key) and
  the flown actor *waits* for it (``wait`` replies, the env does not step): a browser's timer that
  slips on a loaded machine pauses the flight instead of ending it. Silent for PAGE_GONE_S, the page is
  frozen or gone and the flight ends by the lease; if that page is then heard from again, the end is
  counted as one *while the page was live* (``lease_ends_live``), the figure to keep near zero.
- The page watches an actor from the start: the first actor known, then the last that asked (or the
  one the person chose), so Space always has an actor to claim.
- Space on the watched actor claims it at will (a claim ends only by Space or the lease). An actor the
  person released, or lost by the lease, goes to the fallback for ``min_hold_s`` before it is offered
  again.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections import Counter, deque
from collections.abc import Callable, Iterable

import numpy as np

from expert_service.backends import Answer
from expert_service.keymaps import KeyMap, canonical
from protocol.messages import InterventionRequest

log = logging.getLogger(__name__)

STALE_OFFER_S = 0.5
"""An offer whose actor has not asked again for this long is gone (the actor moved on or died)."""
PAGE_GONE_S = 1.0
"""A page silent for this long is not there: requests go to the fallback at once. (Control needs the
much shorter lease; a browser's timers can slip past the lease while the page is still there.)"""


@dataclasses.dataclass
class Offer:
    request: InterventionRequest
    first: float
    last: float

    @property
    def priority(self) -> float:
        return self.request.b - self.request.lam


def percentiles_ms(samples: Iterable[float]) -> dict[str, float]:
    values = np.fromiter(samples, float)
    if values.size == 0:
        return {}
    p50, p99 = np.percentile(values, [50, 99]) * 1e3
    return {"p50_ms": float(p50), "p99_ms": float(p99), "n": float(values.size)}


class Operator:
    """The person's side of the expert service; every method is thread-safe."""

    def __init__(self, keymap: KeyMap, fallback: Callable[[InterventionRequest], Answer] | None,
                 offer_timeout_s: float, lease_s: float, min_hold_s: float, pace_hz: float,
                 clock: Callable[[], float]) -> None:
        self.keymap, self.fallback = keymap, fallback
        self.offer_timeout_s, self.lease_s, self.min_hold_s, self.pace_hz = offer_timeout_s, lease_s, min_hold_s, pace_hz
        self.clock = clock
        self._lock = threading.RLock()
        self.held: frozenset[str] = frozenset()
        self.beat: float | None = None
        self.offers: dict[int, Offer] = {}
        self.flying = -1
        self.claimed = False
        self.flying_since = 0.0
        self.released: dict[int, float] = {}
        self.watch_choice = -1
        self.known: set[int] = set()
        self.key_changed: float | None = None
        self.transit_s = 0.0
        self.human_answers = 0
        self.takeovers = 0
        self.fallbacks: Counter[str] = Counter()
        self.ends: Counter[str] = Counter()
        self.hidden = False
        self.lapsed = False
        self.lapses = 0
        self.lease_end_unseen = False
        self.lease_ends_live = 0
        self.wait_latency: deque[float] = deque(maxlen=10_000)
        self.key_latency: deque[float] = deque(maxlen=10_000)
        self.beat_gaps: deque[float] = deque(maxlen=10_000)

    # ------------------------------------------------------------------ the page
    def page_input(self, keys: Iterable[str], transit_s: float = 0.0, visible: bool = True) -> None:
        """The set of keys held now (also the heartbeat). ``transit_s``: the page → here delay, added
        to the key → env latency. A page that is not ``visible`` (a hidden tab) holds no key, flies
        nothing and takes no offer: its person is not looking."""
        with self._lock:
            now = self.clock()
            self._expire(now)
            if self.lease_end_unseen:
                self.lease_ends_live += 1
                self.lease_end_unseen = False
                log.warning("a flight ended by the lease while the page was still there (%d so far)",
                            self.lease_ends_live)
            self.lapsed = False
            self.hidden = not visible
            if self.hidden:
                keys = ()
                if self.flying >= 0:
                    self.released[self.flying] = now + self.min_hold_s
                    self._land("hidden")
            held = frozenset(canonical(k) for k in keys)
            pressed = held - self.held
            if self.keymap.action(held) != self.keymap.action(self.held):
                self.key_changed, self.transit_s = now, transit_s
            if self.beat is not None:
                self.beat_gaps.append(now - self.beat)
            self.held, self.beat = held, now
            if " " in pressed:
                self._space(now)
            elif pressed & self.keymap.keys and self.flying < 0:
                self._take_head(now)

    def page_watch(self, actor_id: int) -> None:
        with self._lock:
            self.watch_choice = actor_id

    def actor_seen(self, actor_id: int) -> None:
        """An actor of the run is there (its metrics came): one the page can watch from the start."""
        with self._lock:
            self.known.add(actor_id)

    def page_gone(self) -> None:
        """The page's connection closed: a flight ends at once (by the lease), and not while live."""
        with self._lock:
            self.beat = None
            self._expire(self.clock())
            self.lease_end_unseen = False

    def present(self, now: float) -> bool:
        """A page is there and its heartbeat is within the lease: its keys act."""
        return self.beat is not None and now - self.beat <= self.lease_s

    def page_there(self, now: float) -> bool:
        """A visible page was heard from within PAGE_GONE_S: requests wait for the person, a flight goes on."""
        return self.beat is not None and not self.hidden and now - self.beat <= max(self.lease_s, PAGE_GONE_S)

    def _expire(self, now: float) -> None:
        if not self.present(now):
            self.held = frozenset()
        if self.flying >= 0 and not self.page_there(now):
            self.released[self.flying] = now + self.min_hold_s
            self._land("lease")
            self.lease_end_unseen = self.beat is not None
        for actor, offer in list(self.offers.items()):
            if now - offer.last > STALE_OFFER_S:
                del self.offers[actor]

    def _space(self, now: float) -> None:
        if self.flying >= 0:
            self.released[self.flying] = now + self.min_hold_s
            self._land("released")
            return
        target = self._watch()
        if target >= 0:
            self._fly(target, now, claimed=True)

    def _head(self) -> Offer | None:
        return max(self.offers.values(), key=lambda o: (o.priority, -o.first), default=None)

    def _take_head(self, now: float) -> None:
        head = self._head()
        if head is not None:
            self._fly(head.request.actor_id, now, claimed=False)

    def _fly(self, actor: int, now: float, claimed: bool) -> None:
        self.flying, self.claimed, self.flying_since = actor, claimed, now
        self.takeovers += 1
        log.info("the person %s actor %d", "claims" if claimed else "takes", actor)

    def _land(self, reason: str) -> None:
        log.info("actor %d back from the person (%s)", self.flying, reason)
        self.ends[reason] += 1
        self.flying, self.claimed = -1, False

    def _watch(self) -> int:
        """The actor flown, else the head of the queue, else the one the page chose or the last that asked
        (whichever came later), else the first actor known: Space always has an actor to take."""
        if self.flying >= 0:
            return self.flying
        head = self._head()
        if head is not None:
            return head.request.actor_id
        if self.watch_choice >= 0:
            return self.watch_choice
        return min(self.known, default=-1)

    def state(self) -> tuple[int, int, bool]:
        """(watch, claim, present) as the actors are told them."""
        with self._lock:
            now = self.clock()
            self._expire(now)
            return self._watch(), self.flying if self.claimed else -1, self.page_there(now)

    # ------------------------------------------------------------------ the actors
    def answer(self, request: InterventionRequest) -> Answer:
        """The answer to one request; never blocks (a queued request gets ``wait``)."""
        with self._lock:
            now = self.clock()
            self._expire(now)
            actor = request.actor_id
            self.known.add(actor)
            if actor == self.flying:
                return self._fly_step(request, now)
            if request.kind == "watch" or (request.held and request.b < request.lam):
                return Answer(request.agent_action, False, "agent")
            if not self.page_there(now) or self.released.get(actor, -np.inf) > now:
                return self._fall_back(request, 0.0)
            offer = self.offers.get(actor)
            if offer is None or (offer.request.episode, offer.request.step) != (request.episode, request.step):
                offer = self.offers[actor] = Offer(request, now, now)
                self.watch_choice = actor
            offer.request, offer.last = request, now
            if now - offer.first >= self.offer_timeout_s:
                del self.offers[actor]
                return self._fall_back(request, now - offer.first)
            if self.flying < 0 and self.held & self.keymap.keys:
                self._take_head(now)
                if actor == self.flying:
                    return self._fly_step(request, now)
            return Answer(request.agent_action, False, "human", wait=True)

    def _fly_step(self, request: InterventionRequest, now: float) -> Answer:
        offer = self.offers.pop(request.actor_id, None)
        if not self.claimed and request.b < request.lam and now - self.flying_since >= self.min_hold_s:
            self._land("b < lambda")
            return Answer(request.agent_action, False, "agent")
        if not self.present(now):
            self.lapses += not self.lapsed
            self.lapsed = True
            return Answer(request.agent_action, False, "human", wait=True)
        latency = now - offer.first if offer is not None else 0.0
        if offer is not None:
            self.wait_latency.append(latency)
        if self.key_changed is not None:
            self.key_latency.append(now - self.key_changed + self.transit_s)
            self.key_changed = None
        self.human_answers += 1
        return Answer(self.keymap.action(self.held), True, "human", hold=True, pace_hz=self.pace_hz,
                      latency_s=latency)

    def _fall_back(self, request: InterventionRequest, waited: float) -> Answer:
        if self.fallback is None:
            self.fallbacks["agent"] += 1
            return Answer(request.agent_action, False, "agent", latency_s=waited)
        answer = self.fallback(request)
        self.fallbacks[answer.source] += 1
        return answer._replace(latency_s=waited)

    # ------------------------------------------------------------------ what the page shows
    def snapshot(self) -> dict:
        with self._lock:
            now = self.clock()
            self._expire(now)
            offers = sorted(self.offers.values(), key=lambda o: (-o.priority, o.first))
            return {
                "present": self.page_there(now), "watch": self._watch(), "flying": self.flying,
                "actors": sorted(self.known),
                "claimed": self.claimed, "action": self.keymap.action(self.held), "keys": self.keymap.row(self.held),
                "hidden": self.hidden,
                "held_s": now - self.flying_since if self.flying >= 0 else 0.0,
                "queue": [{"actor": o.request.actor_id, "b": o.request.b, "lam": o.request.lam,
                           "waited_s": now - o.first, "timeout_s": self.offer_timeout_s} for o in offers],
                "stats": self.stats(),
            }

    def stats(self) -> dict:
        with self._lock:
            return {"human_answers": self.human_answers, "takeovers": self.takeovers,
                    "fallbacks": dict(self.fallbacks), "ends": dict(self.ends),
                    "lease_ends_live": self.lease_ends_live, "lease_lapses": self.lapses,
                    "wait": percentiles_ms(self.wait_latency), "key_to_env": percentiles_ms(self.key_latency),
                    "heartbeat_gap": percentiles_ms(self.beat_gaps)}
