"""The evaluator's memory of the best weights it has evaluated in full, the policy a run delivers.

DQN's greedy policy swings between weight versions (a 100-episode mean can fall 40 points in 100
updates), so the last weights of a run are one draw among them. With ``eval.deliver = "best"`` the
run delivers the weights whose full evaluation scored highest, and its final evaluation plays those
weights again on fresh episodes: the score a user is told comes from episodes the choice never saw.

With a ``path`` the best is also on disk (replaced atomically each time it changes), so a restarted
evaluator confirms the same weights the learner kept.
"""

from __future__ import annotations

import logging
from pathlib import Path

import msgpack

from protocol.codec import ProtocolError, decode, encode
from protocol.messages import PolicyWeights
from protocol.records import replace_atomically

log = logging.getLogger(__name__)


class BestWeights:
    """The weights of the highest mean return among the full evaluations :meth:`offer` ed; the first of
    equal ones stays (the learner's ``learner.progress.Progress.best_eval`` chooses alike)."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.mean_return: float | None = None
        self.weights: PolicyWeights | None = None
        if path is not None and path.exists():
            self._load(path)

    def _load(self, path: Path) -> None:
        try:
            mean, payload = msgpack.unpackb(path.read_bytes())
            weights = decode(payload, PolicyWeights)
            if not isinstance(mean, float):
                raise ProtocolError(f"mean return {mean!r} is not a float")
        except (ProtocolError, ValueError, TypeError, msgpack.UnpackException) as exc:
            log.error("%s does not hold the best weights (%s); removed", path, exc)
            path.unlink()
            return
        self.mean_return, self.weights = mean, weights
        log.info("best weights so far: v%d (mean %.1f), from an earlier incarnation", weights.version, mean)

    def offer(self, weights: PolicyWeights, mean_return: float) -> bool:
        """Keep ``weights`` if their full evaluation's ``mean_return`` beats the best so far; True if kept."""
        if self.mean_return is not None and mean_return <= self.mean_return:
            return False
        self.mean_return, self.weights = mean_return, weights
        if self.path is not None:
            payload = msgpack.packb([mean_return, encode(weights)])
            replace_atomically(self.path, lambda out: out.write(payload))
        return True
