"""What the operator page shows a person of their cost: the actors' counters added up by the summary's rule,
the expert budget left from each actor's own share, and a report no actor of the run could send dropped."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.summary import human_cost
from expert_service.person_cost import PersonCost
from protocol.config import load_config
from protocol.messages import EpisodeSummary


def report(env_steps: int, person_steps: int, person_handovers: int, share: int, used: int,
           watched: int | None = None) -> dict[str, float]:
    """An actor's metrics; ``watched`` (default: the steps flown, as the agent asked for each) the steps its
    expert was shown."""
    return {"env_steps": env_steps, "watched": used if watched is None else watched, "person_steps": person_steps,
            "person_handovers": person_handovers, "expert_budget": share, "expert_budget_used": used, "lambda": 0.5}


def three_actors(*overrides: str) -> PersonCost:
    """Three actors share a budget of 100 steps (34, 33, 33), at 50 Hz."""
    cfg = load_config(overrides=["expert.backend=human", "run.actors=3", "control.expert_budget=100", *overrides])
    return PersonCost(cfg, render_fps=50.0)


def test_the_page_adds_up_the_actors_counters_as_the_summary_counts_them():
    cost = three_actors()
    cost.on_actor_metrics("0", report(900, 30, 4, 34, 30))
    cost.on_actor_metrics("1", report(700, 41, 2, 33, 41))      # a person flew past the share: none left
    shown = cost.snapshot(person_p50_ms=420.0)
    summary = human_cost(load_config(overrides=["expert.backend=human", "run.actors=3"]),
                         {"env_steps": 1600, "expert_steps": 71, "handovers": 6, "watched": 71},
                         {"human_answers": 71, "response_latency_ms": {"p50": 420.0}}, [], render_fps=50.0)
    assert {k: shown[k] for k in summary["run"]} == summary["run"]
    assert (shown["attended"], shown["reaction_s"], shown["reaction_from"]) == (71 + round(6 * 0.42 * 50), 0.42,
                                                                               summary["reaction_from"])
    assert shown["budget"] == {"steps": 100, "left": 4 + 0 + 33, "left_s": 0.7, "used": 71}
    assert shown["actors_reporting"] == 2 and cost.refused == 0


def test_the_default_reaction_until_the_person_answered_and_the_steps_watched_for_a_watching_method():
    """hgdagger: actor 2 was watched at its first 140 steps, until its share (33) was spent; actor 0 is still
    watched at each of its 90 steps. The person attended 230 of the 590 steps, as the summary counts them."""
    cost = three_actors()
    cost.on_actor_metrics("2", report(500, 10, 2, 33, 12))
    shown = cost.snapshot(person_p50_ms=None)
    assert (shown["attended"], shown["reaction_s"], shown["reaction_measured"]) == (10 + 2 * 50, 1.0, False)
    watching = three_actors("run.algo=hgdagger")
    watching.on_actor_metrics("2", report(500, 10, 2, 33, 33, watched=140))
    watching.on_actor_metrics("0", report(90, 4, 1, 34, 20, watched=90))
    shown = watching.snapshot(person_p50_ms=300.0)
    summary = human_cost(load_config(overrides=["run.algo=hgdagger", "run.actors=3"]),
                         {"env_steps": 590, "expert_steps": 14, "handovers": 3, "watched": 230},
                         {"human_answers": 14, "response_latency_ms": {"p50": 300.0}}, [], render_fps=50.0)
    assert shown["attended"] == summary["run"]["attended"] == 230 and shown["env_steps"] == 590


def summary_of(actor: int, seq: int, person_gaps: list[int]) -> EpisodeSummary:
    """A finished episode whose every expert step the person flew: handovers one more than the gaps."""
    flown = 2 * (len(person_gaps) + 1)
    return EpisodeSummary(actor_id=actor, seq=seq, episode=seq, ret=1.0, length=300, expert_steps=flown,
                          handovers=len(person_gaps) + 1, watched=flown, gaps=np.array(person_gaps, np.int32),
                          person_gaps=np.array(person_gaps, np.int32), outcome="success", env_steps=300 * (seq + 1),
                          policy_version=1)


def test_a_person_called_back_sooner_than_the_reaction_allowance_pays_only_the_steps_away():
    """Actor 0's summarised episode had 3 handovers, 4 and 60 steps apart; its fourth handover is in an
    episode not summarised yet and costs the whole allowance (21 steps: 420 ms at 50 Hz), as the
    summary counts a handover of an episode the run cut short. A resent summary counts once."""
    cost = three_actors()
    first = summary_of(0, 0, [4, 60])
    for summary in (first, first):
        cost.on_episode(summary)
    cost.on_actor_metrics("0", report(400, 8, 4, 34, 8))
    shown = cost.snapshot(person_p50_ms=420.0)
    assert shown["attended"] == 8 + 21 + 4 + 21 + 21
    summary = human_cost(load_config(overrides=["expert.backend=human", "run.actors=3"]),
                         {"env_steps": 400, "expert_steps": 8, "handovers": 4, "watched": 8},
                         {"human_answers": 8, "response_latency_ms": {"p50": 420.0}},
                         [{**{k: getattr(first, k) for k in ("expert_steps", "handovers", "watched")},
                           "gaps": first.gaps.tolist(), "learner_env_steps": 300}], render_fps=50.0)
    assert shown["attended"] == summary["run"]["attended"]


def test_an_older_report_of_an_actor_does_not_replace_a_newer_one():
    cost = three_actors()
    cost.on_actor_metrics("0", report(900, 30, 4, 34, 30))
    cost.on_actor_metrics("0", report(800, 20, 3, 34, 20))
    assert cost.snapshot(None)["flown"] == 30
    cost.on_actor_metrics("0", report(950, 31, 4, 34, 31))
    assert cost.snapshot(None)["flown"] == 31


@pytest.mark.parametrize("actor, values", [
    ("3", report(10, 0, 0, 33, 0)),                        # the run has actors 0-2
    ("²", report(10, 0, 0, 34, 0)),                        # a digit, not an id
    ("0", {"env_steps": 10, "person_steps": 0}),            # an older actor, or not an actor
    ("0", report(10, -1, 0, 34, 0)),
    ("0", report(10, 2.5, 0, 34, 0)),
    ("0", report(2**60, 0, 0, 34, 0)),
    ("0", report(10, 0, 0, 50, 0)),                        # a share the run's config does not give it
    ("0", report(10, 3, 4, 34, 0)),                        # more handovers than steps
    ("0", report(10, 11, 1, 34, 11)),                      # more steps flown than taken
    ("0", report(10, 3, 1, 34, 5, watched=4)),             # fewer steps watched than flown
    ("0", report(10, 3, 1, 34, 5, watched=11)),            # more steps watched than taken
    ("0", {k: v for k, v in report(10, 0, 0, 34, 0).items() if k != "watched"}),   # an actor of before the count
])
def test_a_report_no_actor_of_the_run_could_send_is_counted_and_dropped(actor, values):
    cost = three_actors()
    cost.on_actor_metrics("1", report(100, 5, 1, 33, 5))
    before = cost.snapshot(None)
    cost.on_actor_metrics(actor, values)
    assert cost.refused == 1 and cost.snapshot(None) == before
