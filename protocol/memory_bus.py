"""The whole job in one thread: an in-memory network, a virtual clock, and the simulation that steps the roles.

Every role runs its own code (the same ``step()`` it runs over Zenoh) against a :class:`MemoryBus`
endpoint of one :class:`MemoryNetwork`. Nothing takes wall time: the :class:`Simulation` steps every role
that is due, delivers what they put in the order it was sent, and when nobody is due moves the
:class:`VirtualClock` to the next thing that is (a role's wake-up, a delayed message, a fault). So the same
config and seed give the same run, bit for bit.

With :class:`NetworkFaults` the network, from its own seed, delays (and so reorders), drops and
duplicates messages, as FoundationDB's simulation does: the whole distributed system in one thread, every
failure replayable; :attr:`MemoryNetwork.losses` drop chosen messages. The simulation also takes the
router down for a while (every message lost, every liveliness token gone), cuts one role off (a
partition), and stops a role and starts a fresh one in its place (a killed process: only what it made
durable survives). Once the learner is done, a role that has not ended within the launcher's grace is
ended as the launcher ends it (:meth:`Simulation.terminate_stragglers`).

A handler a role gives its endpoint, or a guarded thread of a role, that raises fails the role as on
Zenoh (``protocol/guard.py``), but the job is one process here: the death is logged, counted and
recorded in :attr:`MemoryNetwork.deaths` with the role's name, and the simulation ends there, failed.
"""

from __future__ import annotations

import dataclasses
import functools
import heapq
import itertools
import logging
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from protocol.bus import Refused, Role, key_matches
from protocol.guard import guarded

log = logging.getLogger(__name__)


class VirtualClock:
    """Time that passes only when the simulation moves it (or a role sleeps)."""

    EPOCH = 1_700_000_000.0
    """What ``wall()`` reads at virtual time 0: a fixed date, so the logs' wall times repeat too."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def wall(self) -> float:
        return self.EPOCH + self.t

    def sleep(self, seconds: float) -> None:
        self.t += max(seconds, 0.0)

    def advance_to(self, t: float) -> None:
        self.t = max(self.t, t)


@dataclasses.dataclass(frozen=True)
class NetworkFaults:
    """What the simulated network does to each message (each copy to each subscriber, each query).

    ``delay_s``: each delivery waits a uniform draw in [0, delay_s] (so messages overtake each other);
    ``drop``: the chance a delivery (or a query's answer) is lost; ``duplicate``: the chance it arrives
    twice."""

    delay_s: float = 0.0
    drop: float = 0.0
    duplicate: float = 0.0

    def __post_init__(self) -> None:
        if self.delay_s < 0 or not 0 <= self.drop < 1 or not 0 <= self.duplicate < 1:
            raise ValueError(f"network faults out of range: {self}")


class _Entity:
    def __init__(self, bus: MemoryBus, kind: str, key: str, handler: Any = None) -> None:
        self.bus, self.kind, self.key, self.handler = bus, kind, key, handler
        self.seen: set[str] = set()
        bus.entities.append(self)
        bus.network.changed()

    def close(self) -> None:
        if self in self.bus.entities:
            self.bus.entities.remove(self)
            self.bus.network.changed()


class MemoryBus:
    """One role's endpoint on a :class:`MemoryNetwork` (the in-memory :class:`~protocol.bus.Bus`)."""

    def __init__(self, network: MemoryNetwork, name: str) -> None:
        self.network, self.name, self.clock = network, name, network.clock
        self.entities: list[_Entity] = []
        self.woken = False
        network.endpoints.append(self)

    def _of(self, kind: str) -> list[_Entity]:
        return [e for e in self.entities if e.kind == kind]

    def put(self, key: str, payload: bytes) -> None:
        self.network.put(self, key, payload)

    def on_death(self, reason: str) -> None:
        """A handler or a guarded thread of this endpoint's role died: the role, and so the job, fails."""
        self.network.deaths.append((self.name, self.clock.now(), reason))

    def subscribe(self, key: str, handler: Callable[[str, bytes], None]) -> _Entity:
        return _Entity(self, "sub", key, guarded(key, handler, self.on_death, "subscriber"))

    def serve(self, key: str, answer: Callable[[str, bytes], bytes]) -> _Entity:
        return _Entity(self, "queryable", key, guarded(key, answer, self.on_death, "queryable", passes=(Refused,)))

    def query(self, key: str, payload: bytes, timeout: float) -> list[bytes]:
        return self.network.query(self, key, payload, timeout)

    def announce(self, key: str) -> _Entity:
        return _Entity(self, "token", key)

    def alive(self, key: str) -> int:
        return sum(key_matches(key, token) for token in self.network.visible_tokens(self))

    def watch(self, key: str, handler: Callable[[str, bool], None]) -> _Entity:
        return _Entity(self, "watch", key, guarded(key, handler, self.on_death, "watcher"))

    def wait(self, timeout: float) -> None:
        raise RuntimeError("a role on the in-memory bus is stepped by its Simulation, it never waits")

    def close(self) -> None:
        self.entities.clear()
        if self in self.network.endpoints:
            self.network.endpoints.remove(self)
        self.network.changed()


class MemoryNetwork:
    """Every endpoint of one simulated job, and what travels between them."""

    def __init__(self, clock: VirtualClock, seed: int = 0, faults: NetworkFaults | None = None) -> None:
        self.clock, self.faults = clock, faults or NetworkFaults()
        self.rng = np.random.default_rng(seed)
        self.endpoints: list[MemoryBus] = []
        self.events: list[tuple[float, int, Callable[[], None]]] = []
        self.order = itertools.count()
        self.router_down = False
        self.cut_off: set[str] = set()
        self.dropped = self.duplicated = 0
        self.losses: list[Callable[[str, bytes], bool]] = []
        """Chosen losses: a put for which one of these says True (given its key and payload) reaches no one,
        counted in ``dropped`` (a test loses exactly the message it means to)."""
        self.deaths: list[tuple[str, float, str]] = []
        """(endpoint, virtual time, reason) of every handler or guarded thread that died."""

    def reachable(self, a: MemoryBus, b: MemoryBus) -> bool:
        return a is b or not (self.router_down or a.name in self.cut_off or b.name in self.cut_off)

    def schedule(self, at: float, action: Callable[[], None]) -> None:
        heapq.heappush(self.events, (at, next(self.order), action))

    def _deliver(self, bus: MemoryBus, sub: _Entity, key: str, payload: bytes | bool) -> Callable[[], None]:
        def arrive() -> None:
            if sub in bus.entities:
                bus.woken = True
                sub.handler(key, payload)

        return arrive

    def _copies(self) -> int:
        """How many copies of one delivery arrive (0: lost), drawn from the network's faults."""
        f = self.faults
        if f.drop and self.rng.random() < f.drop:
            self.dropped += 1
            return 0
        if f.duplicate and self.rng.random() < f.duplicate:
            self.duplicated += 1
            return 2
        return 1

    def put(self, sender: MemoryBus, key: str, payload: bytes) -> None:
        if any(lose(key, payload) for lose in self.losses):
            self.dropped += 1
            return
        for bus in list(self.endpoints):
            for sub in bus._of("sub"):
                if key_matches(sub.key, key) and self.reachable(sender, bus):
                    for _ in range(self._copies()):
                        delay = self.rng.uniform(0, self.faults.delay_s) if self.faults.delay_s else 0.0
                        self.schedule(self.clock.now() + delay, self._deliver(bus, sub, key, payload))

    def query(self, sender: MemoryBus, key: str, payload: bytes, timeout: float) -> list[bytes]:
        """Every reachable queryable answers at once, a refusal too (an error reply, left out of the
        answers, as on Zenoh); when none answers (every one lost or absent) the asker waits its whole
        ``timeout``."""
        replies, answered = [], False
        for bus in list(self.endpoints):
            for queryable in bus._of("queryable"):
                if key_matches(queryable.key, key) and self.reachable(sender, bus) and self._copies():
                    answered = True
                    try:
                        reply = queryable.handler(key, payload)
                    except Refused:
                        continue
                    if reply is not None:
                        replies.append(reply)
        if not answered:
            self.clock.sleep(timeout)
        return replies

    def visible_tokens(self, viewer: MemoryBus) -> list[str]:
        return [t.key for bus in self.endpoints if self.reachable(viewer, bus) for t in bus._of("token")]

    def changed(self) -> None:
        """Tokens, endpoints or faults changed: every watcher learns of each token it gained or lost."""
        for bus in self.endpoints:
            visible = self.visible_tokens(bus)
            for watch in bus._of("watch"):
                now = {t for t in visible if key_matches(watch.key, t)}
                for token in sorted(now - watch.seen):
                    self.schedule(self.clock.now(), self._deliver(bus, watch, token, True))
                for token in sorted(watch.seen - now):
                    self.schedule(self.clock.now(), self._deliver(bus, watch, token, False))
                watch.seen = now

    def set_router(self, up: bool) -> None:
        self.router_down = not up
        self.changed()

    def set_cut_off(self, name: str, cut: bool) -> None:
        (self.cut_off.add if cut else self.cut_off.discard)(name)
        self.changed()

    def deliver_due(self) -> None:
        while self.events and self.events[0][0] <= self.clock.now():
            heapq.heappop(self.events)[2]()

    @property
    def next_event(self) -> float | None:
        return self.events[0][0] if self.events else None


@dataclasses.dataclass
class Slot:
    """A role in the simulation: how to start it on an endpoint, and its current incarnation."""

    name: str
    start: Callable[[MemoryBus], Role]
    role: Role | None = None
    bus: MemoryBus | None = None
    wake_at: float = 0.0
    done: bool = False
    restarts: int = 0
    killed_at: list[float] = dataclasses.field(default_factory=list)
    terminated: bool = False
    """Ended from outside at the job's end (the launcher's SIGTERM to a straggler), not by its own step."""


@dataclasses.dataclass
class Fault:
    """At the first moment ``when()`` holds: ``kind`` ("stop": the role is killed and a fresh one started
    ``down_s`` later; "router": every message lost and every token gone for ``down_s``; "partition": the
    role cut off from everyone for ``down_s``) on ``role``."""

    kind: str
    when: Callable[[], bool]
    down_s: float
    role: str = ""
    happened_at: float | None = None


class Simulation:
    """Steps the roles of one job on a :class:`MemoryNetwork` until ``finished()``. A role whose step says
    it is done is closed at once, as its process would exit: its liveliness tokens go with it."""

    def __init__(self, network: MemoryNetwork, faults: Sequence[Fault] = ()) -> None:
        self.network, self.clock = network, network.clock
        self.slots: list[Slot] = []
        self.faults = list(faults)
        self._due: list[tuple[float, Callable[[], None]]] = []

    def call_at(self, at: float, action: Callable[[], None]) -> None:
        """Call ``action()`` once the virtual clock reaches ``at`` (at once, on the next round, if it has),
        before the roles due then are stepped; the clock moves on to ``at`` if nothing else is due earlier."""
        self._due.append((at, action))

    def add(self, name: str, start: Callable[[MemoryBus], Role]) -> Slot:
        """Start role ``name`` now (its ``start`` builds it on a fresh endpoint)."""
        slot = Slot(name, start)
        self._start(slot)
        self.slots.append(slot)
        return slot

    def _start(self, slot: Slot) -> None:
        slot.bus = MemoryBus(self.network, slot.name)
        slot.role, slot.done, slot.wake_at = slot.start(slot.bus), False, self.clock.now()

    def _kill(self, slot: Slot) -> None:
        """Like SIGKILL: the endpoint vanishes, the role's files are closed, nothing else of it survives."""
        log.info("simulation: %s killed at %.2f s", slot.name, self.clock.now())
        slot.killed_at.append(self.clock.now())
        self._stop(slot)

    @staticmethod
    def _stop(slot: Slot) -> None:
        if slot.role is not None and slot.bus is not None:
            slot.bus.close()
            slot.role.close()
        slot.role = None

    def _restart(self, slot: Slot) -> None:
        log.info("simulation: %s restarted at %.2f s", slot.name, self.clock.now())
        slot.restarts += 1
        self._start(slot)

    def _inject(self) -> None:
        for fault in self.faults:
            if fault.happened_at is not None or not fault.when():
                continue
            fault.happened_at = end = self.clock.now()
            end += fault.down_s
            if fault.kind == "stop":
                slot = self.slot(fault.role)
                self._kill(slot)
                self.call_at(end, functools.partial(self._restart, slot))
            elif fault.kind == "router":
                self.network.set_router(up=False)
                self.call_at(end, lambda: self.network.set_router(up=True))
            elif fault.kind == "partition":
                self.network.set_cut_off(fault.role, cut=True)
                self.call_at(end, functools.partial(self.network.set_cut_off, fault.role, cut=False))
            else:
                raise ValueError(f"unknown fault {fault.kind!r}")
        for due in [p for p in self._due if p[0] <= self.clock.now()]:
            self._due.remove(due)
            due[1]()

    def terminate_stragglers(self) -> None:
        """End every role still running, as the launcher's SIGTERM ends the stragglers at the job's end."""
        for slot in self.slots:
            if slot.role is not None and not slot.done:
                log.info("simulation: %s terminated at %.2f s", slot.name, self.clock.now())
                slot.done = slot.terminated = True
                self._stop(slot)

    def slot(self, name: str) -> Slot:
        return next(s for s in self.slots if s.name == name)

    def run(self, finished: Callable[[], bool], max_virtual_s: float) -> bool:
        """Step until ``finished()``; False if ``max_virtual_s`` of virtual time passed first (looked at on
        every round: roles that are always ready still let time pass, by their queries' timeouts), or a
        role died (``network.deaths`` says which)."""
        while not finished():
            if self.clock.now() > max_virtual_s:
                return False
            self._inject()
            self.network.deliver_due()
            ready = [(s, s.role, s.bus) for s in self.slots if s.role is not None and s.bus is not None and not s.done
                     and (s.bus.woken or s.wake_at <= self.clock.now())]
            for slot, role, bus in ready:
                if self.network.deaths:
                    return False
                bus.woken = False
                pause = role.step()
                if pause is None:
                    slot.done = True
                    self._stop(slot)
                else:
                    slot.wake_at = self.clock.now() + pause
            if self.network.deaths:
                return False
            if ready:
                continue
            times = [s.wake_at for s in self.slots if s.role is not None and not s.done]
            times += [t for t, _ in self._due] + [t for t in (self.network.next_event,) if t is not None]
            if not times or min(times) > max_virtual_s:
                return finished()
            self.clock.advance_to(min(times))
        return True

    def close(self) -> None:
        for slot in self.slots:
            self._stop(slot)
