"""The one resend-until-acknowledged mechanism: chunks, episode summaries, evaluations, the final weights.

A put is lost without a word while the router is away or the receiver is down, so every message that
must arrive is kept here under a sequence number and sent again every ``resend_after_s`` until an
acknowledgement covers it. Acknowledgements are cumulative (``ack(n)``: everything numbered below n
arrived and is durable) and only grow, so a lost one is repaired by the next; the receiver drops what
it has already. The owner calls :meth:`Resender.resend_due` on its own cadence (every step), not only
when it happens to wait for something else.
"""

from __future__ import annotations

from collections.abc import Callable

from protocol.bus import Clock


class Resender:
    """Payloads numbered by seq, each sent again every ``resend_after_s`` until an ack covers it."""

    def __init__(self, send: Callable[[bytes], None], resend_after_s: float, clock: Clock) -> None:
        self.send, self.resend_after_s, self.clock = send, resend_after_s, clock
        self.pending: dict[int, tuple[float, bytes]] = {}
        self.resent = 0

    def restore(self, payloads: dict[int, bytes]) -> None:
        """Take up payloads an earlier incarnation sent; they are due for resending at once."""
        self.pending = {seq: (float("-inf"), payload) for seq, payload in payloads.items()}

    def put(self, seq: int, payload: bytes) -> None:
        self.pending[seq] = (self.clock.now(), payload)
        self.send(payload)

    def ack(self, acked: int) -> bool:
        """Forget every payload with seq < ``acked``; True if there were any."""
        done = [seq for seq in self.pending if seq < acked]
        for seq in done:
            del self.pending[seq]
        return bool(done)

    def resend_due(self) -> int:
        """Send again every payload unacknowledged for ``resend_after_s``; returns how many."""
        now, resent = self.clock.now(), 0
        for seq, (sent_at, payload) in list(self.pending.items()):
            if now - sent_at >= self.resend_after_s:
                self.put(seq, payload)
                resent += 1
        self.resent += resent
        return resent

    def next_due(self) -> float | None:
        """Seconds until the next resend is due (None: nothing pending)."""
        if not self.pending:
            return None
        oldest = min(sent_at for sent_at, _ in self.pending.values())
        return max(0.0, oldest + self.resend_after_s - self.clock.now())

    @property
    def payloads(self) -> dict[int, bytes]:
        return {seq: payload for seq, (_, payload) in self.pending.items()}
