"""Opening Zenoh sessions the same way in every role, and waiting for peers.

Multicast scouting is always off: peers are found through explicit endpoints only, so two runs
on one machine (or two test runs) never see each other unless they share a router.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from types import FrameType
from typing import Generic

import zenoh

from protocol.codec import M, ProtocolError, decode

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
    shared-memory transport off.

    With shared memory on (eclipse-zenoh's default), a process that puts a message above 3 kB to a local peer
    copies it into a 16 MB pool of its own, and every receiver and the router map that pool, locked, until
    they exit: each new publishing process (a restarted learner or actor) cost every subscriber and the router
    about 19 MB for good, without bound (``benchmarks/zenoh_publisher_memory.py``). Over loopback TCP the
    memory stays flat across restarts. A config file cannot turn it back on.
    """
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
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


def decoded_replies(replies: Iterable[zenoh.Reply], expected: type[M]) -> Iterator[M | ProtocolError]:
    """Each ok reply of a query decoded as ``expected``, or the :class:`ProtocolError` saying why it is
    not one; error replies are skipped."""
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            yield decode(reply.ok.payload.to_bytes(), expected)
        except ProtocolError as exc:
            yield exc


class Inbox(Generic[M]):
    """Decodes samples of one message type into a callback, counting protocol errors.

    Used as a Zenoh subscriber callback; the decode happens on Zenoh's thread, so the handler must
    only hand the message over (e.g. to a queue). ``key_of`` gives the key a message must have come
    on (an actor cannot speak for another actor id). With ``raw`` the handler also gets the payload's
    bytes (to store them as they came).
    """

    def __init__(self, expected: type[M], handler: Callable[..., None],
                 key_of: Callable[[M], str] | None = None, raw: bool = False) -> None:
        self.expected = expected
        self.handler = handler
        self.key_of = key_of
        self.raw = raw
        self.errors = 0

    def __call__(self, sample: zenoh.Sample) -> None:
        msg = self.decode(sample)
        if msg is None:
            return
        if self.raw:
            self.handler(msg, sample.payload.to_bytes())
        else:
            self.handler(msg)

    def decode(self, sample: zenoh.Sample | zenoh.Query) -> M | None:
        """The message a sample (or a query's payload) carries; None, logged and counted, if it is bad."""
        try:
            msg = decode(sample.payload.to_bytes() if sample.payload is not None else b"", self.expected)
            if self.key_of is not None and self.key_of(msg) != str(sample.key_expr):
                raise ProtocolError(f"{msg.TYPE} for {self.key_of(msg)} arrived on {sample.key_expr}")
        except ProtocolError as exc:
            self.errors += 1
            log.warning("protocol error on %s: %s", sample.key_expr, exc)
            return None
        return msg


class QueryInbox(Inbox[M]):
    """An :class:`Inbox` for a queryable: the handler gets the message and its query, and must reply and
    then ``drop()`` the query (Zenoh finalises it only then); a bad one is dropped unanswered."""

    def __call__(self, query: zenoh.Query) -> None:  # type: ignore[override]  # a queryable's callback, not a subscriber's
        msg = self.decode(query)
        if msg is None:
            query.drop()
        else:
            self.handler(msg, query)
