"""Batching transitions into numbered chunks, and resending every chunk until the learner acks it.

Zenoh drops a ``put`` silently while the router is away, so delivery is ours: each chunk keeps its
``seq``; the learner acknowledges with ``Credits.acked_seq`` (all chunks below it are stored) and
discards duplicates.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from protocol.codec import encode
from protocol.messages import Transition, chunk_of


class Outbox:
    def __init__(self, actor_id: int, obs_dim: int, chunk_size: int, send: Callable[[bytes], None],
                 resend_after_s: float) -> None:
        self.actor_id = actor_id
        self.chunk_size = chunk_size
        self.send = send
        self.resend_after_s = resend_after_s
        self.rows: list[Transition] = []
        self.obs_dim = obs_dim
        self.next_seq = 0
        self.unacked: dict[int, tuple[float, bytes]] = {}
        self.transitions_sent = 0
        self.resent_chunks = 0

    def add(self, transitions: list[Transition]) -> None:
        self.rows.extend(transitions)
        if len(self.rows) >= self.chunk_size:
            self.flush()

    def flush(self) -> None:
        """Send every pending row, in chunks of at most ``chunk_size`` (an episode's end can add n − 1)."""
        while self.rows:
            self._send_chunk(self.rows[: self.chunk_size])
            self.rows = self.rows[self.chunk_size:]

    def _send_chunk(self, rows: list[Transition]) -> None:
        chunk = chunk_of(self.actor_id, self.next_seq, rows, self.obs_dim)
        payload = encode(chunk)
        self.unacked[self.next_seq] = (time.monotonic(), payload)
        self.send(payload)
        self.next_seq += 1
        self.transitions_sent += len(rows)

    def ack(self, acked_seq: int) -> None:
        """Forget every chunk with seq < ``acked_seq``."""
        for seq in [s for s in self.unacked if s < acked_seq]:
            del self.unacked[seq]

    def resend_due(self) -> None:
        now = time.monotonic()
        for seq, (sent_at, payload) in list(self.unacked.items()):
            if now - sent_at >= self.resend_after_s:
                self.unacked[seq] = (now, payload)
                self.send(payload)
                self.resent_chunks += 1

    @property
    def chunks_sent(self) -> int:
        return self.next_seq
