"""Batching transitions into numbered chunks, and resending every chunk until the learner acks it.

Zenoh drops a ``put`` silently while the router is away, so delivery is ours: each chunk keeps its
``seq``; the learner acknowledges with ``Credits.acked_seq`` (all chunks below it are stored) and
discards duplicates. With a :class:`~actors.journal.Journal` every formed row and every chunk is on
disk before it could be lost, and :meth:`Outbox.restore` takes up what a dead incarnation left.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from actors.journal import ActorProgress, Delivery, Journal
from protocol.codec import encode
from protocol.messages import Transition, chunk_of


class Outbox:
    def __init__(self, actor_id: int, obs_dim: int, chunk_size: int, send: Callable[[bytes], None],
                 resend_after_s: float, journal: Journal | None = None) -> None:
        self.actor_id = actor_id
        self.chunk_size = chunk_size
        self.send = send
        self.resend_after_s = resend_after_s
        self.journal = journal
        self.rows: list[Transition] = []
        self.obs_dim = obs_dim
        self.next_seq = 0
        self.unacked: dict[int, tuple[float, bytes]] = {}
        self.transitions_sent = 0
        self.resent_chunks = 0

    def restore(self) -> ActorProgress | None:
        """Continue an earlier incarnation from the journal: its numbering, its formed rows, and its
        unacknowledged chunks (due for resending at once). Returns its counters, or None if there was none."""
        restored = self.journal.restored if self.journal is not None else None
        if restored is None:
            return None
        self.next_seq, self.transitions_sent, self.resent_chunks = restored.delivery
        self.rows = list(restored.rows)
        self.unacked = {seq: (float("-inf"), payload) for seq, payload in restored.unacked.items()}
        return restored.progress

    @property
    def delivery(self) -> Delivery:
        return Delivery(self.next_seq, self.transitions_sent, self.resent_chunks)

    def add(self, transitions: list[Transition], progress: ActorProgress | None = None) -> None:
        """Queue the rows of one step (chunked once ``chunk_size`` wait); ``progress``, the actor's
        counters after that step, goes to the journal with them."""
        if self.journal is not None:
            self.journal.rows(transitions)
        self.rows.extend(transitions)
        if len(self.rows) >= self.chunk_size:
            self.flush()
        if self.journal is not None and progress is not None:
            self.journal.step(progress, self.delivery)

    def flush(self) -> None:
        """Send every pending row, in chunks of at most ``chunk_size`` (an episode's end can add n − 1)."""
        while self.rows:
            self._send_chunk(self.rows[: self.chunk_size])
            self.rows = self.rows[self.chunk_size:]

    def _send_chunk(self, rows: list[Transition]) -> None:
        chunk = chunk_of(self.actor_id, self.next_seq, rows, self.obs_dim)
        payload = encode(chunk)
        if self.journal is not None:
            self.journal.chunk(self.next_seq, len(rows), payload)
        self.unacked[self.next_seq] = (time.monotonic(), payload)
        self.send(payload)
        self.next_seq += 1
        self.transitions_sent += len(rows)

    def ack(self, acked_seq: int) -> None:
        """Forget every chunk with seq < ``acked_seq``."""
        done = [s for s in self.unacked if s < acked_seq]
        for seq in done:
            del self.unacked[seq]
        if self.journal is not None and done:
            self.journal.ack(acked_seq)
            if self.journal.needs_compaction:
                self.journal.compact({seq: p for seq, (_, p) in self.unacked.items()}, self.rows,
                                     self.delivery)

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

    def close(self) -> None:
        if self.journal is not None:
            self.journal.close()
