"""What the bus hands the learner, held until its step takes it: chunks (bounded), other messages, presence.

The bus's handlers may run on its own thread (Zenoh's) and must never block: :meth:`LearnerInbox.offer`
drops a chunk beyond ``transport.inbox_size`` waiting, and counts it (its actor resends it); the other
messages, a few per second, always get in.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
import time
from collections.abc import Callable
from typing import NamedTuple

from protocol.bus import Clock
from protocol.messages import TransitionChunk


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
    def __init__(self, chunk_slots: int) -> None:
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.slots = threading.BoundedSemaphore(chunk_slots)
        self.dropped_chunks = 0

    def offer(self, chunk: TransitionChunk, payload: bytes) -> None:
        if not self.slots.acquire(blocking=False):
            self.dropped_chunks += 1
            return
        self.queue.put(Arrival(chunk, payload))

    def put(self, msg) -> None:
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


class Window:
    """One metrics interval of the learner: its updates, its time in updates, the process's CPU time."""

    IDLE = {"updates_per_s": 0.0, "train_share": 0.0, "cpu_share": 0.0}

    def __init__(self, clock: Clock, updates: int) -> None:
        self.clock, self.updates, self.training = clock, updates, 0.0
        self.start, self.cpu = clock.now(), time.process_time()

    def close(self, updates: int) -> dict[str, float]:
        """``updates_per_s``; ``train_share``: the share of the interval spent in updates (the rest waits for
        data, moves messages, syncs); ``cpu_share``: CPU time the process got per second of it (below
        ``train_share`` when the machine's other processes take the learner's core)."""
        span = max(self.clock.now() - self.start, 1e-6)
        return {"updates_per_s": (updates - self.updates) / span, "train_share": self.training / span,
                "cpu_share": (time.process_time() - self.cpu) / span}
