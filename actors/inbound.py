"""State the learner pushes to an actor process: the newest weights, each lane's credits and acks, the
stop signal.

Zenoh callbacks write here from their own threads; the actor loop reads between env steps.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterable, Mapping

from protocol.messages import Control, Credits, PolicyWeights


@dataclasses.dataclass
class Grant:
    """One logical actor's latest credits: it may take steps up to ``allowed_steps``; its chunks below
    ``acked_seq`` and episode summaries below ``acked_episodes`` are stored."""

    allowed_steps: int = 0
    acked_seq: int = 0
    acked_episodes: int = 0


class Inbound:
    def __init__(self, actor_ids: Iterable[int] = ()) -> None:
        """``actor_ids``: the logical actors whose credits this process receives (none: the evaluator)."""
        self.grants = {i: Grant() for i in actor_ids}
        self._cond = threading.Condition()
        self._weights: PolicyWeights | None = None
        self.stop = threading.Event()
        self.shutdown = threading.Event()

    def on_weights(self, msg: PolicyWeights) -> None:
        with self._cond:
            if self._weights is None or msg.version > self._weights.version or msg.final:
                self._weights = msg
            self._cond.notify_all()

    def on_credits(self, msg: Credits) -> None:
        grant = self.grants.get(msg.actor_id)
        if grant is None:
            return
        with self._cond:
            grant.allowed_steps = max(grant.allowed_steps, msg.allowed_steps)
            grant.acked_seq = max(grant.acked_seq, msg.acked_seq)
            grant.acked_episodes = max(grant.acked_episodes, msg.acked_episodes)
            self._cond.notify_all()

    def may_step(self, actor_id: int, steps: int) -> bool:
        """Whether logical actor ``actor_id``, having taken ``steps``, may take the next."""
        return self.grants[actor_id].allowed_steps > steps

    def on_control(self, msg: Control) -> None:
        """Either command ends a training actor; only ``shutdown`` ends the evaluator."""
        with self._cond:
            self.stop.set()
            if msg.command == "shutdown":
                self.shutdown.set()
            self._cond.notify_all()

    def take_weights(self, newer_than: int) -> PolicyWeights | None:
        """The newest weights if their version exceeds ``newer_than`` (or they are final)."""
        with self._cond:
            w = self._weights
        if w is not None and (w.version > newer_than or w.final):
            return w
        return None

    def wait_weights(self, timeout: float) -> PolicyWeights | None:
        with self._cond:
            self._cond.wait_for(lambda: self._weights is not None or self.stop.is_set(), timeout)
            return self._weights

    def wait_credit(self, steps: Mapping[int, int], timeout: float) -> bool:
        """Wait until any logical actor of ``steps`` (id → steps taken) may take its next step; False on
        timeout or stop."""
        with self._cond:
            return self._cond.wait_for(lambda: any(self.may_step(i, n) for i, n in steps.items())
                                       or self.stop.is_set(), timeout) and not self.stop.is_set()

    def wait_acked(self, sent: Mapping[int, tuple[int, int]], timeout: float) -> bool:
        """Wait until, for every logical actor of ``sent`` (id → (chunks, summaries)), its first chunks
        and episode summaries are acknowledged."""
        def acked() -> bool:
            return all(self.grants[i].acked_seq >= chunks and self.grants[i].acked_episodes >= summaries
                       for i, (chunks, summaries) in sent.items())

        with self._cond:
            return self._cond.wait_for(acked, timeout)
