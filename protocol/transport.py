"""Zenoh: sessions opened the same way in every role, and the :class:`~protocol.bus.Bus` over one.

Multicast scouting is always off: peers are found through explicit endpoints only, so two runs
on one machine (or two test runs) never see each other unless they share a router.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from collections.abc import Callable
from types import FrameType
from typing import Any

import zenoh

from protocol.bus import Clock, Refused, WallClock
from protocol.guard import OnDeath, exit_role, guarded

log = logging.getLogger(__name__)


class SignalStop(threading.Event):
    """Set by SIGINT or SIGTERM (``signal``: the one that came), or by a role's own loop."""

    def __init__(self) -> None:
        super().__init__()
        self.signal: int | None = None

    def exit_code(self) -> int:
        """What the process exits with: 0 when it ended because the run did, 128 + the signal's number
        when a signal stopped it (the shell's convention), so that a launcher can tell a role stopped
        from outside mid-run, and restart it, from one that finished."""
        return 0 if self.signal is None else 128 + self.signal


def set_from_signal_handler(event: threading.Event) -> None:
    """``event.set()`` for a signal handler: on a thread of its own, because the handler runs in the main
    thread, which may hold the event's lock (inside its ``wait``) at that moment, and the lock is not
    reentrant."""
    threading.Thread(target=event.set, daemon=True).start()


def stop_on_signals() -> SignalStop:
    """An event that SIGINT or SIGTERM sets; every role's loop watches it, then closes and exits."""
    stop = SignalStop()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.signal = signum
        set_from_signal_handler(stop)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    return stop


def session_config(
    mode: str = "client",
    connect: list[str] | tuple[str, ...] = (),
    listen: list[str] | tuple[str, ...] = (),
    config_file: str | None = None,
) -> zenoh.Config:
    """A Zenoh config: from ``config_file`` if given, then mode/endpoints, multicast scouting off and Zenoh's
    shared-memory transport off. A router or peer also skips ``scouting/delay`` (Zenoh's default holds its
    ``open`` 500 ms for scouted peers, and with multicast off there are none).

    With shared memory on (eclipse-zenoh's default), a process that puts a message above 3 kB to a local peer
    copies it into a 16 MB pool of its own, and every receiver and the router map that pool, locked, until
    they exit: each new publishing process (a restarted learner or actor) cost every subscriber and the router
    about 19 MB for good, without bound (``benchmarks/zenoh_publisher_memory.py``). Over loopback TCP the
    memory stays flat across restarts. A config file cannot turn it back on.
    """
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if mode != "client":
        conf.insert_json5("scouting/delay", "0")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        conf.insert_json5("connect/timeout_ms", "-1" if mode == "client" else "0")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf


def wait_alive(session: zenoh.Session, key: str, count: int = 1, timeout: float = 30.0,
               stop: threading.Event | None = None) -> bool:
    """Wait until ``count`` liveliness tokens match ``key``; False on timeout or ``stop``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not (stop and stop.is_set()):
        replies = session.liveliness().get(key, timeout=1.0)
        if sum(1 for r in replies if r.ok is not None) >= count:
            return True
        time.sleep(0.1)
    return False


def guarded_subscriber(session: zenoh.Session, key: str, handler: Callable[[str, bytes], None],
                       on_death: OnDeath = exit_role, then: Callable[[], None] | None = None) -> zenoh.Subscriber:
    """A Zenoh subscriber on ``key`` whose ``handler(key, payload)`` runs :func:`~protocol.guard.guarded` on
    Zenoh's thread, then ``then()``: one that raises is logged, counted and fails its process (``on_death``)
    instead of dying silently there. Every subscriber of every process is declared through here."""
    guarded_handler = guarded(key, handler, on_death, "subscriber")

    def on_sample(sample: zenoh.Sample) -> None:
        guarded_handler(str(sample.key_expr), sample.payload.to_bytes())
        if then is not None:
            then()

    return session.declare_subscriber(key, on_sample)


class _Declared:
    """A Zenoh entity a :class:`ZenohBus` declared; closing it undeclares it."""

    def __init__(self, bus: ZenohBus, entity: Any) -> None:
        self.bus, self.entity = bus, entity
        bus.declared.append(self)

    def close(self) -> None:
        if self in self.bus.declared:
            self.bus.declared.remove(self)
            self.entity.undeclare()


class ZenohBus:
    """The :class:`~protocol.bus.Bus` over one Zenoh session (the caller opens and closes the session).

    Every put goes through a publisher declared once per key, blocking under congestion rather than
    dropping (an outage still drops: no route, nothing to block on). ``session`` stays reachable for the
    parts that exist only on Zenoh (a person's operator page). Every handler runs :func:`~protocol.guard.guarded`
    on Zenoh's thread: one that raises fails the role (``on_death``, by default the process exits).
    """

    def __init__(self, session: zenoh.Session, clock: Clock | None = None, on_death: OnDeath = exit_role) -> None:
        self.session = session
        self.clock = clock or WallClock()
        self.on_death = on_death
        self.declared: list[_Declared] = []
        self.publishers: dict[str, zenoh.Publisher] = {}
        self.queriers: dict[tuple[str, float], zenoh.Querier] = {}
        self.arrived = threading.Event()

    def put(self, key: str, payload: bytes) -> None:
        publisher = self.publishers.get(key)
        if publisher is None:
            publisher = self.publishers[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK)
        publisher.put(payload)

    def subscribe(self, key: str, handler: Callable[[str, bytes], None]) -> _Declared:
        return _Declared(self, guarded_subscriber(self.session, key, handler, self.on_death, self.arrived.set))

    def serve(self, key: str, answer: Callable[[str, bytes], bytes]) -> _Declared:
        guarded_answer = guarded(key, answer, self.on_death, "queryable", passes=(Refused,))

        def on_query(query: zenoh.Query) -> None:
            """Reply once (not at all if the handler died), then drop the query at once: Zenoh finalises a
            query only when it is dropped, and a lingering reference (a logged exception's traceback)
            would keep the asker waiting."""
            try:
                try:
                    reply = guarded_answer(str(query.key_expr),
                                           query.payload.to_bytes() if query.payload is not None else b"")
                except Refused as exc:
                    query.reply_err(str(exc))
                    return
                if reply is not None:
                    query.reply(query.key_expr, reply)
            finally:
                query.drop()

        return _Declared(self, self.session.declare_queryable(key, on_query))

    def query(self, key: str, payload: bytes, timeout: float) -> list[bytes]:
        querier = self.queriers.get((key, timeout))
        if querier is None:
            querier = self.queriers[(key, timeout)] = self.session.declare_querier(key, timeout=timeout)
        try:
            return [r.ok.payload.to_bytes() for r in querier.get(payload=payload) if r.ok is not None]
        except zenoh.ZError as exc:
            log.warning("query on %s failed: %s", key, exc)
            return []

    def announce(self, key: str) -> _Declared:
        return _Declared(self, self.session.liveliness().declare_token(key))

    def alive(self, key: str) -> int:
        return sum(1 for r in self.session.liveliness().get(key, timeout=1.0) if r.ok is not None)

    def watch(self, key: str, handler: Callable[[str, bool], None]) -> _Declared:
        handler = guarded(key, handler, self.on_death, "watcher")

        def on_token(sample: zenoh.Sample) -> None:
            handler(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            self.arrived.set()

        return _Declared(self, self.session.liveliness().declare_subscriber(key, on_token, history=True))

    def wait(self, timeout: float) -> None:
        self.arrived.wait(timeout)
        self.arrived.clear()

    def close(self) -> None:
        for entity in reversed(self.declared):
            entity.close()
        for querier in self.queriers.values():
            querier.undeclare()
        for publisher in self.publishers.values():
            publisher.undeclare()
        self.queriers, self.publishers = {}, {}
