"""What a person's work at the operator page has cost so far, and what is left of the expert budget.

The source is the training actors' own counters, which every actor sends in its metrics (every
``transport.metrics_every_s`` and once more when it ends; ``actors/runner.py``): its env steps, the
steps a person chose and their handovers (runs of consecutive person's steps within an episode,
``actors/core.py``), the steps an expert watched (was asked about), its share of
``control.expert_budget`` and the expert steps it has counted against that share (a person's and a
fallback program's alike: both spend the budget). Attended steps follow :mod:`protocol.cost`, the rule
of ``summary.json``, with the gaps between the person's handovers from the episode summaries
(``EpisodeSummary.person_gaps``, each counted once): a handover of an episode not yet summarised costs
the whole reaction allowance until its summary comes. The gaps are this process's memory: after a restart
of the expert service (or a ``--resume``) the handovers of the episodes summarised before it cost the
whole allowance on the page, which then counts more than ``summary.json`` (exact, from the episodes'
log). Each actor's counters are checked as they arrive:
a report that is not one an actor of this run could send is counted and dropped.
"""

from __future__ import annotations

import logging
import re
import threading

from protocol import cost
from protocol.config import Config
from protocol.messages import EpisodeSummary

log = logging.getLogger(__name__)

COUNTERS = ("env_steps", "watched", "person_steps", "person_handovers", "expert_budget", "expert_budget_used")
"""The values of an actor's metrics this reads, each a count."""
MAX_COUNT = 2**53
ACTOR_ID = re.compile(r"[0-9]{1,7}")


class PersonCost:
    """The actors' latest counters (thread-safe), and what they add up to."""

    def __init__(self, cfg: Config, render_fps: float) -> None:
        self.gate, self.pace = cfg.method.gate, cfg.flying_pace(render_fps)
        self.shares = [cfg.expert_budget_share(i) for i in range(cfg.logical_actors)]
        self.counts: dict[int, dict[str, int]] = {}
        self.gaps: dict[int, list[int]] = {}
        self.summarised: set[tuple[int, int]] = set()
        self.refused = 0
        self._lock = threading.Lock()

    def _problem(self, actor: str, values: dict[str, float]) -> str:
        """What is wrong with actor ``actor``'s counters (``""`` if nothing)."""
        if not ACTOR_ID.fullmatch(actor) or int(actor) >= len(self.shares):
            return f"actor {actor!r} is not one of the run's {len(self.shares)} training actors"
        missing = [k for k in COUNTERS if k not in values]
        if missing:
            return f"no {', '.join(missing)}"
        bad = [k for k in COUNTERS if not (0 <= values[k] <= MAX_COUNT and values[k] == int(values[k]))]
        if bad:
            return f"{', '.join(bad)} not a count"
        v = {k: int(values[k]) for k in COUNTERS}
        if v["expert_budget"] != self.shares[int(actor)]:
            return f"a budget share of {v['expert_budget']} steps where the run's config gives it {self.shares[int(actor)]}"
        if not v["person_handovers"] <= v["person_steps"] <= v["env_steps"] or v["expert_budget_used"] > v["env_steps"]:
            return "more handovers than steps, or more steps flown than taken"
        if not v["expert_budget_used"] <= v["watched"] <= v["env_steps"]:
            return "fewer steps watched than flown, or more than taken"
        return ""

    def on_actor_metrics(self, actor: str, values: dict[str, float]) -> None:
        """One training actor's metrics; a report older than the one kept (fewer env steps) is ignored."""
        problem = self._problem(actor, values)
        with self._lock:
            if problem:
                self.refused += 1
                log.warning("actor metrics dropped (%d so far): %s", self.refused, problem)
                return
            counts = {k: int(values[k]) for k in COUNTERS}
            kept = self.counts.get(int(actor))
            if kept is None or counts["env_steps"] >= kept["env_steps"]:
                self.counts[int(actor)] = counts

    def on_episode(self, summary: EpisodeSummary) -> None:
        """An episode summary (a decoded, checked message): the gaps between the person's handovers in it,
        once per summary however often it is resent."""
        with self._lock:
            if (summary.actor_id, summary.seq) in self.summarised:
                return
            self.summarised.add((summary.actor_id, summary.seq))
            self.gaps.setdefault(summary.actor_id, []).extend(summary.person_gaps.tolist())

    def snapshot(self, person_p50_ms: float | None) -> dict:
        """The person's cost over the run so far (``protocol.cost``'s fields, with the rule's inputs) and the
        budget: its steps, what is left of it (each actor's share it has not used; an actor not heard from
        yet has used none) in steps and in seconds of flying at the run's pace. ``person_p50_ms``: the
        page's response latency p50 when the person answered (None: the default reaction)."""
        reaction_s, reaction_from = cost.reaction_seconds(person_p50_ms)
        with self._lock:
            counts = [self.counts.get(i) for i in range(len(self.shares))]
            gaps = [g for i, c in enumerate(counts) if c for g in self.gaps.get(i, [])[:c["person_handovers"]]]
        total = {k: sum(c[k] for c in counts if c) for k in COUNTERS}
        spent = cost.cost(self.gate, total["env_steps"], total["person_steps"], total["person_handovers"],
                          reaction_s * self.pace, watched=total["watched"], gaps=gaps)
        left = sum(max(share - (c["expert_budget_used"] if c else 0), 0) for share, c in zip(self.shares, counts))
        return {**spent.as_dict(self.pace), "gate": self.gate, "pace_hz": self.pace, "reaction_s": round(reaction_s, 3),
                "reaction_from": reaction_from, "reaction_measured": person_p50_ms is not None,
                "actors_reporting": sum(c is not None for c in counts),
                "budget": {"steps": sum(self.shares), "left": left, "left_s": round(left / self.pace, 1),
                           "used": total["expert_budget_used"]}}
