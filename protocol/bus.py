"""What a role needs of the network and of time, and nothing more: the bus and the clock.

Every role is a ``step()`` over its transport-free core and a :class:`Bus`; ``step`` does whatever is due
now, never blocks for long, and returns how long the role may sleep if nothing arrives (None: the role is
done). :func:`run_steps` is the whole loop on a real network; the in-memory bus's simulation steps the
same roles one after the other on a virtual clock (``protocol/memory_bus.py``). Two implementations:
Zenoh (``protocol/transport.py``) and in-memory (``protocol/memory_bus.py``).

Handlers given to :meth:`Bus.subscribe`, :meth:`Bus.serve` and :meth:`Bus.watch` may run on the bus's own
thread (Zenoh's), so they only hand their message over (a queue, a counter under a lock, a reply built
from state the role owns). Both buses run them guarded (``protocol/guard.py``): a handler that raises
(other than a queryable's :class:`Refused`) is counted and fails its role.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Generic, Protocol, TypeVar

from protocol.codec import Message, ProtocolError, decode

M = TypeVar("M", bound=Message)

log = logging.getLogger(__name__)


class Clock(Protocol):
    def now(self) -> float:
        """Seconds on a monotonic clock: every deadline, timeout and cadence of a role."""

    def wall(self) -> float:
        """Seconds since the epoch, for the logs' ``wall_time`` fields only."""

    def sleep(self, seconds: float) -> None:
        """Let ``seconds`` pass (a person's pace; a query nobody answered)."""


class WallClock:
    """Time as the machine tells it."""

    def now(self) -> float:
        return time.monotonic()

    def wall(self) -> float:
        return time.time()

    def sleep(self, seconds: float) -> None:
        time.sleep(max(seconds, 0.0))


class Handle(Protocol):
    def close(self) -> None:
        """Undeclare the subscription, queryable or liveliness token."""


class Refused(Exception):
    """Raised by a :meth:`Bus.serve` handler for a query it will not answer: the asker gets an error
    reply (which :meth:`Bus.query` leaves out) rather than waiting out its timeout."""


class Bus(Protocol):
    """One role's endpoint on the network."""

    @property
    def clock(self) -> Clock:
        """The time every role on this bus reads."""

    def put(self, key: str, payload: bytes) -> None:
        """Send to every subscriber of ``key``; lost without a word if nobody is reachable now."""

    def subscribe(self, key: str, handler: Callable[[str, bytes], None]) -> Handle:
        """``handler(key, payload)`` for every put matching the key expression ``key``."""

    def serve(self, key: str, answer: Callable[[str, bytes], bytes]) -> Handle:
        """Answer queries on ``key`` with ``answer(key, payload)`` (or :class:`Refused`)."""

    def query(self, key: str, payload: bytes, timeout: float) -> list[bytes]:
        """The answers of every queryable on ``key`` that replied within ``timeout`` (errors left out)."""

    def announce(self, key: str) -> Handle:
        """A liveliness token on ``key``, until closed or until this endpoint is gone."""

    def alive(self, key: str) -> int:
        """How many liveliness tokens match ``key`` now."""

    def watch(self, key: str, handler: Callable[[str, bool], None]) -> Handle:
        """``handler(token key, alive)`` for every token matching ``key`` that exists now or comes or goes."""

    def wait(self, timeout: float) -> None:
        """Until something arrives for this endpoint, or ``timeout`` has passed."""

    def close(self) -> None:
        """Undeclare everything this endpoint declared."""

    def on_death(self, reason: str) -> None:
        """A handler or a guarded thread of this endpoint's role died (``protocol/guard.py``): fail the role
        (on Zenoh its process exits 70; on the in-memory bus the simulated run fails)."""


class Role(Protocol):
    def step(self) -> float | None:
        """Do what is due now; the seconds until the next thing is due unless a message comes (None: done)."""

    def close(self) -> None:
        """Release what the role holds (its entities on the bus, its files)."""


def run_steps(role: Role, bus: Bus) -> None:
    """A role's ``run()``: step until done, waiting between steps for what the step asked or a message."""
    while (pause := role.step()) is not None:
        if pause > 0:
            bus.wait(pause)


def decoded_replies(replies: Iterable[bytes], expected: type[M]) -> Iterator[M | ProtocolError]:
    """Each reply of a query decoded as ``expected``, or the :class:`ProtocolError` saying why it is not one."""
    for reply in replies:
        try:
            yield decode(reply, expected)
        except ProtocolError as exc:
            yield exc


class Inbox(Generic[M]):
    """Decodes payloads of one message type into a callback, counting protocol errors.

    ``inbox.on`` is a :meth:`Bus.subscribe` handler, or a :func:`~protocol.transport.guarded_subscriber`'s
    (the Zenoh entities of the operator page, the launcher and the bench); it may run on the bus's thread,
    so the callback must only hand the message over. ``key_of`` gives the key a message must have come on
    (an actor cannot speak for another actor id). With ``raw`` the callback also gets the payload's bytes
    (to store them as they came).
    """

    def __init__(self, expected: type[M], handler: Callable[..., None],
                 key_of: Callable[[M], str] | None = None, raw: bool = False) -> None:
        self.expected = expected
        self.handler = handler
        self.key_of = key_of
        self.raw = raw
        self.errors = 0

    def on(self, key: str, payload: bytes) -> None:
        msg = self.decode(key, payload)
        if msg is None:
            return
        if self.raw:
            self.handler(msg, payload)
        else:
            self.handler(msg)

    def decode(self, key: str, payload: bytes) -> M | None:
        """The message ``payload`` carries; None, logged and counted, if it is bad."""
        try:
            msg = decode(payload, self.expected)
            if self.key_of is not None and self.key_of(msg) != key:
                raise ProtocolError(f"{msg.TYPE} for {self.key_of(msg)} arrived on {key}")
        except ProtocolError as exc:
            self.errors += 1
            log.warning("protocol error on %s: %s", key, exc)
            return None
        return msg


def key_matches(expr: str, key: str) -> bool:
    """Whether ``key`` matches the key expression ``expr`` (``*``: one chunk, ``**``: any number)."""
    return _match(expr.split("/"), key.split("/"))


def _match(expr: list[str], key: list[str]) -> bool:
    if not expr:
        return not key
    if expr[0] == "**":
        return any(_match(expr[1:], key[i:]) for i in range(len(key) + 1))
    return bool(key) and expr[0] in ("*", key[0]) and _match(expr[1:], key[1:])
