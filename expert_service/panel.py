"""The operator page's live panel: what the run's episode summaries and metrics add up to."""

from __future__ import annotations

import threading
from collections import deque

from protocol.messages import EpisodeSummary, Metrics

PLOTTED_EPISODES = 2_000
RECENT_EPISODES = 50
LEARNER_VALUES = ("env_steps", "updates", "updates_per_s", "weight_version", "recent_return", "last_eval",
                  "evaluations", "replay_expert_fraction")


class Panel:
    """Episodes, training return over env steps, the expert's share of steps, the learner's progress.
    An actor resends a summary until the learner acknowledges it; each is counted once."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.episodes = 0
        self.steps = 0
        self.expert_steps = 0
        self.wins = 0
        self.returns: deque[tuple[int, float]] = deque(maxlen=PLOTTED_EPISODES)
        self.recent: deque[tuple[int, int]] = deque(maxlen=RECENT_EPISODES)
        self.learner: dict[str, float] = {}
        self.env_steps: dict[int, int] = {}
        self.seen: set[tuple[int, int]] = set()

    def on_episode(self, summary: EpisodeSummary) -> None:
        with self._lock:
            if (summary.actor_id, summary.seq) in self.seen:
                return
            self.seen.add((summary.actor_id, summary.seq))
            self.episodes += 1
            self.steps += summary.length
            self.expert_steps += summary.expert_steps
            self.wins += summary.outcome == "success"
            self.env_steps[summary.actor_id] = summary.env_steps
            self.returns.append((sum(self.env_steps.values()), summary.ret))
            self.recent.append((summary.expert_steps, summary.length))

    def on_metrics(self, metrics: Metrics) -> None:
        if metrics.role == "learner":
            with self._lock:
                self.learner = {k: v for k, v in metrics.values.items() if k in LEARNER_VALUES}

    def snapshot(self) -> dict:
        with self._lock:
            recent_len = sum(n for _, n in self.recent)
            return {
                "episodes": self.episodes, "wins": self.wins,
                "expert_share": self.expert_steps / self.steps if self.steps else 0.0,
                "recent_expert_share": sum(e for e, _ in self.recent) / recent_len if recent_len else 0.0,
                "returns": [[s, round(r, 2)] for s, r in self.returns],
                "learner": dict(self.learner),
            }
