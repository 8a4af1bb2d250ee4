"""The learner's metrics: one interval's rates, and the values ``metrics.jsonl`` and the bus get."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from learner.progress import Progress
from protocol.bus import Clock

if TYPE_CHECKING:
    from learner.core import LearnerCore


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


def learner_metrics(core: LearnerCore, progress: Progress, protocol_errors: int,
                    rates: dict[str, float] | None) -> dict[str, float]:
    """What the learner reports each interval (``rates``: :meth:`Window.close`'s, None at the run's end)."""
    inserted = core.replay.inserted
    return {"env_steps": inserted, "episodes": progress.episodes, "expert_steps": core.expert_steps,
            "expert_share": core.expert_steps / max(inserted, 1), "recent_return": progress.recent_return,
            "updates": core.ddqn.updates, **(rates or Window.IDLE), "weight_version": core.version,
            "replay_expert_fraction": core.replay.expert_fraction,
            "replay_fill": core.replay.size / core.replay.capacity, "replay_expert_rows": core.replay.expert_rows,
            "replay_expert_rows_lost": core.replay.expert_rows_lost, "protocol_errors": protocol_errors,
            "policy_lag": core.policy_lag,
            "last_eval": progress.evals[-1]["mean_return"] if progress.evals else 0.0,
            "evaluations": len(progress.evals), **core.last_stats}
