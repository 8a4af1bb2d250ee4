"""The run's progress as the learner sees it: episodes, outcomes, evaluations, and when it was solved."""

from __future__ import annotations

from collections import deque
from types import SimpleNamespace

import numpy as np

from protocol.envs import OUTCOMES
from protocol.messages import EpisodeSummary, EvalResult


def eval_record(msg: EvalResult) -> dict:
    return {"weight_version": msg.weight_version, "env_steps": msg.env_steps, "episodes": int(msg.returns.shape[0]),
            "mean_return": float(msg.returns.mean()), "std_return": float(msg.returns.std()),
            "outcomes": {k: int(v) for k, v in msg.outcomes.items()}, "final": msg.final}


class Progress:
    """Counts episodes and outcomes and judges evaluations against the solve threshold.

    Solved: a full evaluation (``eval_episodes`` greedy episodes) whose mean return reaches
    ``threshold``; with no threshold (the env defines none and the config sets none) never. With
    ``replayed_final`` (``eval.deliver = "best"``) the final evaluation plays again weights a full
    evaluation already judged, and does not judge them twice: a second draw of the same weights would
    be a second chance to pass.
    """

    def __init__(self, threshold: float | None, eval_episodes: int, max_episodes: int,
                 replayed_final: bool = False) -> None:
        self.threshold, self.eval_episodes, self.max_episodes = threshold, eval_episodes, max_episodes
        self.replayed_final = replayed_final
        self.episodes = 0
        self.outcomes = dict.fromkeys(OUTCOMES, 0)
        self.recent_returns: deque[float] = deque(maxlen=20)
        self.evals: list[dict] = []
        self.final_eval: dict | None = None
        self.solved_at: int | None = None

    def on_episode(self, msg: EpisodeSummary | SimpleNamespace) -> bool:
        """Count one episode; True once the episode budget is used up."""
        self.episodes += 1
        self.outcomes[msg.outcome] += 1
        self.recent_returns.append(msg.ret)
        return 0 < self.max_episodes <= self.episodes

    def on_eval(self, record: dict) -> bool:
        """Record one evaluation; True if it is the first that solves the task."""
        full = record["episodes"] >= self.eval_episodes
        if record["final"]:
            self.final_eval = record
        else:
            self.evals.append(record)
        solved = (self.threshold is not None and full and record["mean_return"] >= self.threshold
                  and not (record["final"] and self.replayed_final))
        if solved and self.solved_at is None:
            self.solved_at = record["env_steps"]
            return True
        return False

    def full_eval_of(self, version: int) -> dict | None:
        """The last full evaluation, not the final one, that played weight ``version`` (None: there is none)."""
        played = [e for e in self.evals if e["weight_version"] == version and e["episodes"] >= self.eval_episodes]
        return played[-1] if played else None

    @property
    def best_eval(self) -> dict | None:
        """With ``eval.deliver = "best"``: the full evaluation that chose the weights the final one played
        again (the evaluator chooses, ``actors.eval_journal``); None before the final evaluation, or if it
        played weights no full evaluation judged (``eval.deliver = "final"``)."""
        return None if self.final_eval is None else self.full_eval_of(self.final_eval["weight_version"])

    def last_weights_eval(self, last_version: int) -> dict | None:
        """The full evaluation of the run's last weights (``last_version``): the final one, or with
        ``replayed_final`` the candidate evaluation the evaluator played of them before it (None: none)."""
        return self.full_eval_of(last_version) if self.replayed_final else self.final_eval

    @property
    def recent_return(self) -> float:
        return float(np.mean(self.recent_returns)) if self.recent_returns else 0.0
