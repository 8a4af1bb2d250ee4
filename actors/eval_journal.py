"""What the evaluation actor must remember across its incarnations to deliver the run's best policy.

DQN's greedy policy swings between weight versions (a 100-episode mean can fall 40 points in 100
updates), so the last weights of a run are one draw among them. With ``eval.deliver = "best"`` the run
delivers the weights whose full evaluation scored highest, and its final evaluation plays them again on
fresh episodes: the score a user is told comes from episodes the choice never saw. That needs, kept
together in one file (``evaluator.state`` in the journal, replaced atomically at each change):

- the count of evaluations begun: evaluation i plays the reset seeds from ``seed + 10,000·i``, so no two
  evaluations of a run play the same episodes, a successor's neither;
- every evaluation played (its identity), so a successor does not play again one that may be logged
  already: a second score of the same identity would be dropped by the learner as a resend;
- the best weights so far and their mean return;
- what is due next: the env steps of the next evaluation, and the weights whose screen reached the
  threshold and earned a full evaluation not yet played (a successor plays it);
- the candidate sent and not yet acknowledged, with its weights: it joins the best once the learner
  acknowledges it, by this incarnation or by a successor that resends it from ``evaluator.pending``, and
  only if the learner kept its weights (``EvalAck.kept``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import msgpack

from protocol.codec import ProtocolError, decode, encode
from protocol.messages import PolicyWeights
from protocol.records import replace_atomically

log = logging.getLogger(__name__)

Identity = tuple[int, int, bool]


class EvaluatorJournal:
    """The state above, in memory only with ``path`` None (the in-memory bus, where no role restarts)."""

    def __init__(self, path: Path | None, first_at: int) -> None:
        """``first_at``: the env steps of the first evaluation, where a run without a journal starts."""
        self.path = path
        self.begun = 0
        self.next_at = first_at
        self.full_due: PolicyWeights | None = None
        self.played: set[Identity] = set()
        self.best: tuple[float, PolicyWeights] | None = None
        self.unconfirmed: tuple[Identity, float, PolicyWeights] | None = None
        if path is not None and path.exists():
            self._load(path)

    def _load(self, path: Path) -> None:
        try:
            state = msgpack.unpackb(path.read_bytes())
            begun, played = int(state["begun"]), {(int(v), int(n), bool(f)) for v, n, f in state["played"]}
            best = None if state["best"] is None else (float(state["best"][0]), decode(state["best"][1], PolicyWeights))
            unconfirmed = None if state["unconfirmed"] is None else (
                _identity(state["unconfirmed"][0]), float(state["unconfirmed"][1]),
                decode(state["unconfirmed"][2], PolicyWeights))
            next_at = int(state.get("next_at", self.next_at))
            full_due = None if state.get("full_due") is None else decode(state["full_due"], PolicyWeights)
        except (ProtocolError, ValueError, TypeError, KeyError, IndexError, msgpack.UnpackException) as exc:
            log.error("%s is not the evaluator's state (%s); removed, starting afresh", path, exc)
            path.unlink()
            return
        self.begun, self.played, self.best, self.unconfirmed = begun, played, best, unconfirmed
        self.next_at, self.full_due = next_at, full_due
        if best is not None:
            log.info("best weights so far: v%d (mean %.1f), from an earlier incarnation", best[1].version, best[0])

    def _save(self) -> None:
        if self.path is None:
            return
        state: dict[str, Any] = {
            "begun": self.begun, "played": sorted(self.played),
            "best": None if self.best is None else [self.best[0], encode(self.best[1])],
            "unconfirmed": None if self.unconfirmed is None else [list(self.unconfirmed[0]), self.unconfirmed[1],
                                                                  encode(self.unconfirmed[2])],
            "next_at": self.next_at, "full_due": None if self.full_due is None else encode(self.full_due)}
        payload = msgpack.packb(state)
        replace_atomically(self.path, lambda out: out.write(payload))

    @property
    def best_weights(self) -> PolicyWeights | None:
        return None if self.best is None else self.best[1]

    def begin(self) -> int:
        """The index of the evaluation about to be played (its block of reset seeds)."""
        index = self.begun
        self.begun += 1
        self._save()
        return index

    def due(self, next_at: int, full_due: PolicyWeights | None) -> None:
        """What is due next: the env steps of the next evaluation, and the weights whose screen earned a
        full evaluation (None: none)."""
        self.next_at, self.full_due = next_at, full_due
        self._save()

    def played_one(self, identity: Identity, candidate: tuple[float, PolicyWeights] | None,
                   due: tuple[int, PolicyWeights | None] | None) -> None:
        """An evaluation played, about to be sent; ``candidate`` (mean return, weights): a full one that
        joins the best once acknowledged (:meth:`acknowledged`); ``due``: what is due after it, as
        :meth:`due` takes it (None: unchanged), written in the same replacement of the file."""
        self.played.add(identity)
        if candidate is not None:
            self.unconfirmed = identity, *candidate
        if due is not None:
            self.next_at, self.full_due = due
        self._save()

    def acknowledged(self, identity: Identity, kept: bool) -> None:
        """The learner has logged ``identity``: if it is the candidate in flight, it joins the best when its
        mean beats the best so far (the first of equal ones stays), and when the learner ``kept`` its
        weights (a learner restarted since they were published holds none of them: they cannot be delivered)."""
        if self.unconfirmed is None or self.unconfirmed[0] != identity:
            return
        _, mean, weights = self.unconfirmed
        self.unconfirmed = None
        if not kept:
            log.warning("the learner did not keep the weights of candidate eval v%d (mean %.1f); it cannot be delivered",
                        identity[0], mean)
        elif self.best is None or mean > self.best[0]:
            self.best = mean, weights
        self._save()

    def not_in_flight(self, pending: Identity | None) -> None:
        """A successor found ``pending`` to resend (None: nothing): a candidate recorded as in flight but not
        that one never reached the learner, so it never counts."""
        if self.unconfirmed is not None and self.unconfirmed[0] != pending:
            log.info("candidate eval v%d was never sent; it does not count", self.unconfirmed[0][0])
            self.unconfirmed = None
            self._save()


def _identity(value: Any) -> Identity:
    version, episodes, final = value
    return int(version), int(episodes), bool(final)
