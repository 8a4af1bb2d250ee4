"""A person's cost in the units they pay it: steps flown, handovers, steps watched, seconds at the run's pace.

Read by the actors (an expert budget given in seconds), the launcher's summary and the report, so
that every one of them counts a person's time the same way.

- **flown**: env steps the expert chose.
- **handovers**: separate interventions (a run of consecutive expert steps within one episode); each
  is a context switch for the person.
- **attended**: env steps a person must be watching. A robot-gated method (the agent asks at b ≥ λ)
  costs the steps flown plus a reaction allowance R per handover: ``reaction_s`` × the pace, where
  ``reaction_s`` is the page's measured response latency when a person flew the run, and
  :data:`DEFAULT_REACTION_S` otherwise. A person called back after g agent steps away pays only
  min(g, R) (the windows of R steps before each handover are counted once where they overlap: called
  back sooner than R, the person had not looked away); the gaps are the episodes' own
  (``EpisodeSummary.gaps``), and a handover whose gap is not known (an episode's first, one of an
  episode cut short) costs the whole R. Never more than the env steps there were. A human-gated method
  (the expert watches every step and decides) costs the steps the expert watched, as the actors counted
  them (``EpisodeSummary.watched``): every env step while an actor's share of the expert budget lasts,
  none after (nobody watches any more), never more than the env steps there were. A demonstration costs
  the steps flown and a reaction at each of its episodes' start (each is a handover; the env waits for
  the person, so nothing overlaps). A method without an expert costs nothing.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Sequence

GATES = ("robot", "human", "demo", "none")
"""Who decides that the expert acts: the agent (``robot``), the watching expert (``human``), the run's
plan (``demo``: the expert flies a demonstration, whole episodes, as ``bc``'s), nobody."""

DEFAULT_REACTION_S = 1.0
"""A person's reaction allowance per handover when no page measured one (no person flew the run)."""

MEASURED = "the page's response latency p50"
DEFAULT = "default (no person answered)"


def reaction_seconds(person_p50_ms: float | None) -> tuple[float, str]:
    """A person's reaction allowance per handover in seconds, and where it comes from: the page's measured
    response latency (request → the person's answer, p50) when a person answered, else
    :data:`DEFAULT_REACTION_S` (``person_p50_ms`` None)."""
    if person_p50_ms is None:
        return DEFAULT_REACTION_S, DEFAULT
    return person_p50_ms / 1000.0, MEASURED


_SECONDS = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*s\s*$")


def budget_problem(value: int | str) -> str:
    """What is wrong with an expert budget (``""`` if nothing): steps as an int ≥ 0, or ``"<number>s"``."""
    if isinstance(value, int):
        return "" if value >= 0 else "must be >= 0 steps"
    return "" if _SECONDS.match(value) else 'must be steps (an integer >= 0) or seconds of flying such as "20s"'


def budget_steps(value: int | str, pace_hz: float) -> int:
    """The budget in env steps: ``value`` itself, or its seconds of flying × ``pace_hz`` (rounded down)."""
    if isinstance(value, int):
        return value
    match = _SECONDS.match(value)
    if match is None:
        raise ValueError(f"expert budget {value!r}: {budget_problem(value)}")
    return int(float(match.group(1)) * pace_hz)


def flying_pace(operator_pace_hz: float, render_fps: float) -> float:
    """Steps per second a person flies at: the operator's configured pace, else the env's ``render_fps``."""
    return operator_pace_hz if operator_pace_hz > 0 else render_fps


@dataclasses.dataclass(frozen=True)
class Cost:
    """A person's cost over some stretch of a run (the whole run, or up to the solve)."""

    env_steps: int
    flown: int
    handovers: int
    attended: int

    @property
    def mean_handover(self) -> float | None:
        """Mean length of a handover in steps (None without any)."""
        return self.flown / self.handovers if self.handovers else None

    def as_dict(self, pace_hz: float) -> dict:
        return {"env_steps": self.env_steps, "flown": self.flown, "handovers": self.handovers,
                "mean_handover_steps": None if self.mean_handover is None else round(self.mean_handover, 2),
                "attended": self.attended, "flown_s": round(self.flown / pace_hz, 1),
                "attended_s": round(self.attended / pace_hz, 1)}


def cost(gate: str, env_steps: int, flown: int, handovers: int, reaction_steps: float, *, watched: int,
         gaps: Sequence[int] = ()) -> Cost:
    """The cost of ``env_steps`` steps of which the expert watched ``watched`` and flew ``flown`` in
    ``handovers`` handovers, a person reacting in R = ``reaction_steps`` steps: robot-gated, ``flown`` +
    Σ_gaps min(g, R) + R per handover without a known gap (``gaps``: those known, at most one per
    handover), rounded to whole steps and at most ``env_steps``; a demonstration, ``flown`` + R per
    handover (each an episode's start); human-gated, the steps watched, at most ``env_steps``."""
    if gate not in GATES:
        raise ValueError(f"unknown gate {gate!r} (known: {', '.join(GATES)})")
    if len(gaps) > handovers:
        raise ValueError(f"{len(gaps)} gaps for {handovers} handovers")
    overlapping = (handovers - len(gaps)) * reaction_steps + sum(min(g, reaction_steps) for g in gaps)
    asked, demonstrated = flown + round(overlapping), flown + round(handovers * reaction_steps)
    attended = {"robot": min(asked, env_steps), "demo": demonstrated, "human": min(watched, env_steps), "none": 0}[gate]
    return Cost(env_steps, flown, handovers, attended)
