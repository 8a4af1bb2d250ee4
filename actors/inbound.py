"""State the learner pushes to an actor process: the newest weights, each lane's credits and acks, the
stop signal.

The bus's handlers write here (from Zenoh's threads on Zenoh); the actor's step reads between env steps.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterable, Mapping

from protocol.messages import Control, Credits, PolicyWeights


@dataclasses.dataclass
class Grant:
    """One logical actor's latest credits: it may take steps up to ``allowed_steps``; its chunks below
    ``acked_seq`` and episode summaries below ``acked_episodes`` are stored; ``final_status``: its final
    status is logged."""

    allowed_steps: int = 0
    acked_seq: int = 0
    acked_episodes: int = 0
    final_status: bool = False


class Inbound:
    def __init__(self, actor_ids: Iterable[int] = ()) -> None:
        """``actor_ids``: the logical actors whose credits this process receives (none: the evaluator)."""
        self.grants = {i: Grant() for i in actor_ids}
        self._lock = threading.Lock()
        self._weights: PolicyWeights | None = None
        self.stop = threading.Event()
        self.shutdown = threading.Event()

    def on_weights(self, msg: PolicyWeights) -> None:
        with self._lock:
            if self._weights is None or msg.version > self._weights.version or msg.final:
                self._weights = msg

    def on_credits(self, msg: Credits) -> None:
        grant = self.grants.get(msg.actor_id)
        if grant is None:
            return
        with self._lock:
            grant.allowed_steps = max(grant.allowed_steps, msg.allowed_steps)
            grant.acked_seq = max(grant.acked_seq, msg.acked_seq)
            grant.acked_episodes = max(grant.acked_episodes, msg.acked_episodes)
            grant.final_status = grant.final_status or msg.final_status

    def may_step(self, actor_id: int, steps: int) -> bool:
        """Whether logical actor ``actor_id``, having taken ``steps``, may take the next."""
        return self.grants[actor_id].allowed_steps > steps

    def on_control(self, msg: Control) -> None:
        """Either command ends a training actor; only ``shutdown`` ends the evaluator."""
        with self._lock:
            self.stop.set()
            if msg.command == "shutdown":
                self.shutdown.set()

    def take_weights(self, newer_than: int) -> PolicyWeights | None:
        """The newest weights if their version exceeds ``newer_than`` (or they are final)."""
        with self._lock:
            w = self._weights
        if w is not None and (w.version > newer_than or w.final):
            return w
        return None

    def acked(self, sent: Mapping[int, tuple[int, int]]) -> bool:
        """Whether, for every logical actor of ``sent`` (id → (chunks, summaries)), its first chunks and
        episode summaries are acknowledged."""
        return all(self.grants[i].acked_seq >= chunks and self.grants[i].acked_episodes >= summaries
                   for i, (chunks, summaries) in sent.items())
