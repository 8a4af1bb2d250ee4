"""State the learner pushes to an actor: the newest weights, credits and acks, the stop signal.

Zenoh callbacks write here from their own threads; the actor loop reads between env steps.
"""

from __future__ import annotations

import threading

from protocol.messages import Control, Credits, PolicyWeights


class Inbound:
    def __init__(self, actor_id: int | None) -> None:
        self.actor_id = actor_id
        self._cond = threading.Condition()
        self._weights: PolicyWeights | None = None
        self.allowed_steps = 0
        self.acked_seq = 0
        self.acked_episodes = 0
        self.stop = threading.Event()
        self.shutdown = threading.Event()

    def on_weights(self, msg: PolicyWeights) -> None:
        with self._cond:
            if self._weights is None or msg.version > self._weights.version or msg.final:
                self._weights = msg
            self._cond.notify_all()

    def on_credits(self, msg: Credits) -> None:
        if msg.actor_id != self.actor_id:
            return
        with self._cond:
            self.allowed_steps = max(self.allowed_steps, msg.allowed_steps)
            self.acked_seq = max(self.acked_seq, msg.acked_seq)
            self.acked_episodes = max(self.acked_episodes, msg.acked_episodes)
            self._cond.notify_all()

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

    def wait_credit(self, steps: int, timeout: float) -> bool:
        """Wait until the actor may take step ``steps + 1``; False on timeout or stop."""
        with self._cond:
            return self._cond.wait_for(lambda: self.allowed_steps > steps or self.stop.is_set(), timeout) \
                and not self.stop.is_set()

    def wait_acked(self, chunks: int, summaries: int, timeout: float) -> bool:
        """Wait until the first ``chunks`` chunks and ``summaries`` episode summaries are acknowledged."""
        with self._cond:
            return self._cond.wait_for(lambda: self.acked_seq >= chunks and self.acked_episodes >= summaries,
                                       timeout)
