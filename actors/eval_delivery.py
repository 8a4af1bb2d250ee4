"""Delivering the evaluator's results until the learner acknowledges them.

A result is the payload of a query on ``eval/results``; the learner's queryable replies with an
:class:`~protocol.messages.EvalAck` only once the result is in ``evals.jsonl`` and synced, and answers a
result it has logged already without logging it again, so asking again is always safe. A ``put`` would
vanish while the learner is down or the router away; a query without a reply is simply asked again.

With a ``pending`` path the result awaiting its acknowledgement is also on disk (replaced atomically
before it is first sent, removed once acknowledged), so a restarted evaluator delivers what the dead one
had not had acknowledged.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path

import zenoh

from protocol.codec import ProtocolError, decode, encode
from protocol.keys import Keys
from protocol.messages import EvalAck, EvalResult
from protocol.records import replace_atomically
from protocol.transport import decoded_replies, wait_alive

log = logging.getLogger(__name__)

RETRY_PAUSE_S = 0.5


def describe(identity: tuple[int, int, bool]) -> str:
    version, episodes, final = identity
    return f"eval v{version} ({episodes} episodes{', final' if final else ''})"


class ResultSender:
    def __init__(self, session: zenoh.Session, keys: Keys, ack_timeout_s: float, pending: Path | None,
                 stop: threading.Event, halted: Callable[[], bool]) -> None:
        """``ack_timeout_s``: how long one query waits for the learner's reply before it is asked again;
        ``halted()`` ends a delivery early (the result stays pending on disk)."""
        self.session, self.keys, self.ack_timeout_s = session, keys, ack_timeout_s
        self.pending, self.stop, self.halted = pending, stop, halted
        if pending is not None:
            pending.parent.mkdir(parents=True, exist_ok=True)
        self.resent = 0
        self.errors = 0

    def send(self, result: EvalResult) -> EvalAck | None:
        """Deliver ``result``: its acknowledgement, or None if halted first."""
        payload = encode(result)
        if self.pending is not None:
            replace_atomically(self.pending, lambda out: out.write(payload))
        log.info("%s sending", describe(result.identity))
        return self._deliver(payload, result.identity)

    def send_pending(self) -> EvalAck | None:
        """Deliver the result an earlier incarnation left unacknowledged; None if there is none."""
        if self.pending is None or not self.pending.exists():
            return None
        payload = self.pending.read_bytes()
        try:
            result = decode(payload, EvalResult)
        except ProtocolError as exc:
            log.error("%s is not an evaluation result (%s); removed", self.pending, exc)
            self.pending.unlink()
            return None
        log.info("%s from an earlier incarnation, sending", describe(result.identity))
        return self._deliver(payload, result.identity)

    def _deliver(self, payload: bytes, identity: tuple[int, int, bool]) -> EvalAck | None:
        attempts = 0
        while not self.halted():
            if not wait_alive(self.session, self.keys.alive("learner", 0), timeout=1.0, stop=self.stop):
                continue
            attempts += 1
            ack = self._ask(payload, identity)
            if ack is not None:
                if self.pending is not None:
                    self.pending.unlink(missing_ok=True)
                self.resent += attempts - 1
                log.info("%s acknowledged%s after %d attempt(s)", describe(identity),
                         " (logged already)" if ack.duplicate else "", attempts)
                return ack
            self.stop.wait(RETRY_PAUSE_S)
        return None

    def _ask(self, payload: bytes, identity: tuple[int, int, bool]) -> EvalAck | None:
        """One query; the learner's acknowledgement of ``identity``, or None (no learner, no reply yet)."""
        try:
            replies = list(self.session.get(self.keys.eval_results, payload=payload, timeout=self.ack_timeout_s))
        except zenoh.ZError as exc:
            log.warning("eval results query failed: %s", exc)
            return None
        for ack in decoded_replies(replies, EvalAck):
            if isinstance(ack, ProtocolError):
                self.errors += 1
                log.warning("bad eval acknowledgement: %s", ack)
            elif ack.identity == identity:
                return ack
        return None
