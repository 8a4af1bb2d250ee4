"""What the bus hands the learner, held until its step takes it: chunks (bounded), other messages, presence.

The bus's handlers may run on its own thread (Zenoh's) and must never block: :meth:`LearnerInbox.offer`
drops a chunk beyond ``transport.inbox_size`` waiting, and counts it (its actor resends it); the other
messages, a few per second, always get in.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
from collections.abc import Callable
from typing import NamedTuple

from protocol.bus import Bus, Inbox
from protocol.keys import Keys
from protocol.messages import ActorStatus, EpisodeSummary, EvalResult, Metrics, TransitionChunk


class Arrival(NamedTuple):
    """A chunk as decoded and the bytes it came in (the durable log keeps those)."""

    chunk: TransitionChunk
    payload: bytes


@dataclasses.dataclass
class Presence:
    """A liveliness token appeared or went away (exit, crash, or a router outage): actor ``actor_id``'s, or
    the evaluator's (``actor_id`` None)."""

    actor_id: int | None
    alive: bool


class LearnerInbox:
    """The learner's subscriptions (each actor's chunks, episodes and status on its own keys, the
    evaluations, the actors' and the evaluator's liveliness) and what they delivered, in arrival order.
    ``role_metrics`` gets every role's metrics as they come (the TensorBoard board)."""

    def __init__(self, bus: Bus, keys: Keys, chunk_slots: int, role_metrics: Callable[[Metrics], None]) -> None:
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.slots = threading.BoundedSemaphore(chunk_slots)
        self.dropped_chunks = 0
        chunks: Inbox[TransitionChunk] = Inbox(TransitionChunk, self.offer, lambda m: keys.transitions(m.actor_id),
                                               raw=True)
        episodes: Inbox[EpisodeSummary] = Inbox(EpisodeSummary, self.put, lambda m: keys.episodes(m.actor_id))
        status: Inbox[ActorStatus] = Inbox(ActorStatus, self.put, lambda m: keys.actor_status(m.actor_id))
        self.inboxes: list[Inbox] = [chunks, episodes, status, Inbox(EvalResult, self.put), Inbox(Metrics, role_metrics)]
        keyed = (keys.transitions("*"), keys.episodes("*"), keys.actor_status("*"), keys.eval_results, keys.metrics_all)
        self.handles = [bus.subscribe(key, inbox.on) for key, inbox in zip(keyed, self.inboxes)]
        self.handles += [bus.watch(keys.alive_all("actor"), self.presence),
                         bus.watch(keys.alive("evaluator", "eval"), self.presence)]

    @property
    def protocol_errors(self) -> int:
        return sum(i.errors for i in self.inboxes)

    def offer(self, chunk: TransitionChunk, payload: bytes) -> None:
        if not self.slots.acquire(blocking=False):
            self.dropped_chunks += 1
            return
        self.queue.put(Arrival(chunk, payload))

    def put(self, msg: object) -> None:
        self.queue.put(msg)

    def presence(self, key: str, alive: bool) -> None:
        """A :meth:`~protocol.bus.Bus.watch` handler for the actors' tokens and the evaluator's."""
        role, ident = key.rsplit("/", 2)[-2:]
        if role == "evaluator":
            self.queue.put(Presence(None, alive))
        elif ident.isdigit():
            self.queue.put(Presence(int(ident), alive))

    def drain(self, handle: Callable[[object], None]) -> None:
        """Hand every message waiting now to ``handle``, in the order they came."""
        while True:
            try:
                msg = self.queue.get_nowait()
            except queue.Empty:
                return
            if isinstance(msg, Arrival):
                self.slots.release()
            handle(msg)

    def close(self) -> None:
        for handle in reversed(self.handles):
            handle.close()
