"""The table of methods: what each ``run.algo`` is, read by every role, the launcher and the report.

Adding a method is one entry here plus, where it names a new one, its weighting or sampler class
(registered in ``learner.weighting.WEIGHTINGS`` / ``learner.sampling.SAMPLERS``).
"""

from __future__ import annotations

import dataclasses

QUERIES = ("none", "takeover", "watch")


@dataclasses.dataclass(frozen=True)
class Method:
    """One training method.

    :param name: the ``run.algo`` value.
    :param query: what the actor asks the expert: ``none`` (no expert), ``takeover`` (the agent hands
        control over at b ≥ λ, eq. 3) or ``watch`` (the expert sees every step and itself decides to
        take over, PHIL's supervisor).
    :param weighting: the replay's loss weights (eq. 5 and variants), a key of ``learner.weighting.WEIGHTINGS``.
    :param sampler: how a batch is drawn, a key of ``learner.sampling.SAMPLERS``.
    :param updates_priorities: the learner writes new sampling priorities after every update.
    :param imitation: the large-margin imitation term applies to the expert's rows.
    :param gate: who decides that the expert acts, which sets what a person pays (``protocol.cost``):
        ``robot`` (the agent asks: the steps flown and a reaction per handover), ``human`` (the expert
        watches every step: every env step) or ``none`` (no expert).
    :param summary: one line for the command line's help and the report.
    """

    name: str
    query: str
    weighting: str
    sampler: str
    updates_priorities: bool
    imitation: bool
    gate: str
    summary: str

    @property
    def uses_expert(self) -> bool:
        return self.query != "none"


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("udwer", "takeover", "udwer", "expert_share", False, True, "robot",
           "control transfer at b >= lambda, bounded uncertainty weights, the expert's share drawn per batch"),
    Method("eq5", "takeover", "eq5", "uniform", False, True, "robot",
           "control transfer at b >= lambda, the paper's eq. 5 weights taken literally"),
    Method("uniform", "takeover", "uniform", "uniform", False, True, "robot",
           "control transfer at b >= lambda, uniform replay"),
    Method("phil", "watch", "uniform", "prioritized", True, True, "human",
           "PHIL-style: the expert watches every step and takes over in risky states; prioritised replay"),
    Method("ddqn", "none", "uniform", "uniform", False, False, "none", "double DQN alone, no expert"),
)}


def method(name: str) -> Method:
    """The method called ``name``; ValueError naming the known ones otherwise."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r} (known: {', '.join(METHODS)})") from None
