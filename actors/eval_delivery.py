"""Delivering the evaluator's results until the learner acknowledges them.

A result is put on ``eval/results`` and resent (:class:`~protocol.resend.Resender`) until an
:class:`~protocol.messages.EvalAck` of its identity comes on ``eval/acks``; the learner sends one only once
the result is in ``evals.jsonl`` and synced, and acknowledges a result it has logged already without
logging it again, so sending again is always safe.

With a ``pending`` path the result awaiting its acknowledgement is also on disk (replaced atomically
before it is first sent, removed once acknowledged), so a restarted evaluator delivers what the dead one
had not had acknowledged.
"""

from __future__ import annotations

import logging
from pathlib import Path

from protocol.bus import Bus, Inbox
from protocol.codec import ProtocolError, decode, encode
from protocol.keys import Keys
from protocol.messages import EvalAck, EvalResult
from protocol.records import replace_atomically
from protocol.resend import Resender

log = logging.getLogger(__name__)


def describe(identity: tuple[int, int, bool]) -> str:
    version, episodes, final = identity
    return f"eval v{version} ({episodes} episodes{', final' if final else ''})"


class ResultSender:
    """One result at a time: :meth:`send` it, then call :meth:`delivered` every step until it says so."""

    def __init__(self, bus: Bus, keys: Keys, resend_after_s: float, pending: Path | None) -> None:
        self.pending = pending
        if pending is not None:
            pending.parent.mkdir(parents=True, exist_ok=True)
        self.resender = Resender(lambda payload: bus.put(keys.eval_results, payload), resend_after_s, bus.clock)
        self.acked: set[tuple[int, int, bool]] = set()
        self.duplicates: set[tuple[int, int, bool]] = set()
        self.kept: set[tuple[int, int, bool]] = set()
        self.inbox = Inbox(EvalAck, self._on_ack)
        self.handle = bus.subscribe(keys.eval_acks, self.inbox.on)
        self.identity: tuple[int, int, bool] | None = None
        self.resent_before = 0

    def _on_ack(self, ack: EvalAck) -> None:
        """On the bus's thread: ``kept`` is filled before the identity shows as acknowledged to ``step()``."""
        if ack.kept:
            self.kept.add(ack.identity)
        (self.duplicates if ack.duplicate else self.acked).add(ack.identity)

    @property
    def errors(self) -> int:
        return self.inbox.errors

    @property
    def resent(self) -> int:
        return self.resender.resent

    @property
    def waiting(self) -> bool:
        return self.identity is not None

    def send(self, result: EvalResult) -> None:
        payload = encode(result)
        if self.pending is not None:
            replace_atomically(self.pending, lambda out: out.write(payload))
        log.info("%s sending", describe(result.identity))
        self.acked.discard(result.identity)
        self.duplicates.discard(result.identity)
        self.identity, self.resent_before = result.identity, self.resender.resent
        self.resender.put(0, payload)

    def send_pending(self) -> bool:
        """Take up the result an earlier incarnation left unacknowledged (False: there is none)."""
        if self.pending is None or not self.pending.exists():
            return False
        payload = self.pending.read_bytes()
        try:
            result = decode(payload, EvalResult)
        except ProtocolError as exc:
            log.error("%s is not an evaluation result (%s); removed", self.pending, exc)
            self.pending.unlink()
            return False
        log.info("%s from an earlier incarnation, sending", describe(result.identity))
        self.identity, self.resent_before = result.identity, self.resender.resent
        self.resender.restore({0: payload})
        self.resender.resend_due()
        return True

    def delivered(self) -> bool:
        """Whether the result sent is acknowledged (then it is forgotten); else resend it if due."""
        if self.identity is None:
            return True
        if self.identity not in self.acked | self.duplicates:
            self.resender.resend_due()
            return False
        self.resender.ack(1)
        if self.pending is not None:
            self.pending.unlink(missing_ok=True)
        log.info("%s acknowledged%s after %d resend(s)", describe(self.identity),
                 " (logged already)" if self.identity in self.duplicates else "", self.resender.resent - self.resent_before)
        self.identity = None
        return True

    def next_due(self) -> float | None:
        return self.resender.next_due()

    def close(self) -> None:
        self.handle.close()
