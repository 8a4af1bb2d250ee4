"""Batching transitions into numbered chunks, and resending every chunk and every episode summary until
the learner acknowledges it.

Zenoh drops a ``put`` silently while the router is away (or the learner is down), so delivery is ours:
each chunk keeps its ``seq`` and each summary its own ``seq``; the learner acknowledges both with
cumulative counts in ``Credits`` (``acked_seq``: all chunks below it are stored; ``acked_episodes``: all
summaries below it are logged) and discards duplicates; both resend through
:class:`~protocol.resend.Resender`. With a :class:`~actors.journal.Journal` every
formed row, chunk and summary is on disk before it could be lost, and :meth:`Outbox.restore` takes up
what a dead incarnation left.
"""

from __future__ import annotations

from collections.abc import Callable

from actors.journal import ActorProgress, Delivery, Journal
from protocol.bus import Clock, WallClock
from protocol.codec import encode
from protocol.messages import EpisodeSummary, Transition, chunk_of
from protocol.resend import Resender


def _no_summaries(payload: bytes) -> None:
    raise ValueError("this outbox was made without send_summary: it sends no episode summaries")


class Outbox:
    def __init__(self, actor_id: int, obs_dim: int, chunk_size: int, send: Callable[[bytes], None],
                 resend_after_s: float, journal: Journal | None = None,
                 send_summary: Callable[[bytes], None] | None = None, clock: Clock | None = None) -> None:
        """``send`` puts a chunk on the bus, ``send_summary`` an episode summary (an actor that sends
        none passes no ``send_summary``); ``clock`` times the resends (the wall clock by default)."""
        self.actor_id = actor_id
        self.chunk_size = chunk_size
        self.journal = journal
        self.rows: list[Transition] = []
        self.obs_dim = obs_dim
        self.next_seq = 0
        clock = clock or WallClock()
        self.chunks = Resender(send, resend_after_s, clock)
        self.summaries = Resender(send_summary or _no_summaries, resend_after_s, clock)
        self.transitions_sent = 0
        self.resent_chunks = 0
        self.resent_summaries = 0

    def restore(self) -> ActorProgress | None:
        """Continue an earlier incarnation from the journal: its numbering, its formed rows, and its
        unacknowledged chunks and summaries (due for resending at once). Returns its counters, or None
        if there was none."""
        restored = self.journal.restored if self.journal is not None else None
        if restored is None:
            return None
        self.next_seq, self.transitions_sent, self.resent_chunks = restored.delivery
        self.rows = list(restored.rows)
        self.chunks.restore(restored.unacked)
        self.summaries.restore(restored.summaries)
        return restored.progress

    @property
    def unacked(self) -> dict[int, tuple[float, bytes]]:
        """The chunks sent and not yet acknowledged: seq → (when last sent, payload)."""
        return self.chunks.pending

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

    def add_summary(self, summary: EpisodeSummary) -> None:
        """Send a finished episode's summary; it is kept (in the journal too) until acknowledged."""
        payload = encode(summary)
        if self.journal is not None:
            self.journal.summary(summary.seq, payload)
        self.summaries.put(summary.seq, payload)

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
        self.chunks.put(self.next_seq, payload)
        self.next_seq += 1
        self.transitions_sent += len(rows)

    def ack(self, acked_seq: int, acked_episodes: int = 0) -> None:
        """Forget every chunk with seq < ``acked_seq`` and every summary with seq < ``acked_episodes``."""
        chunks_done = self.chunks.ack(acked_seq)
        summaries_done = self.summaries.ack(acked_episodes)
        if self.journal is not None and (chunks_done or summaries_done):
            self.journal.ack(acked_seq, acked_episodes)
            if self.journal.needs_compaction:
                self.journal.compact(self.chunks.payloads, self.summaries.payloads, self.rows, self.delivery)

    def resend_due(self) -> None:
        self.resent_chunks += self.chunks.resend_due()
        self.resent_summaries += self.summaries.resend_due()

    @property
    def chunks_sent(self) -> int:
        return self.next_seq

    def close(self) -> None:
        if self.journal is not None:
            self.journal.close()
