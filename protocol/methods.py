"""The table of methods: what each ``run.algo`` is, read by every role, the launcher and the report.

Nothing outside this table and the learner's two class registries branches on a method's name (a test
scans the packages for it): every behaviour a method needs is a field of its entry or a class the entry
names. Adding a method:

1. one ``Method`` entry in :data:`METHODS` — what the actor asks the expert (``query``), the replay's
   weighting and sampler by name, whether the imitation term applies, a one-line summary;
2. only if it needs a weighting or sampler that does not exist yet: the class in ``learner/weighting.py``
   or ``learner/sampling.py``, registered under a new name in that module's ``WEIGHTINGS`` /
   ``SAMPLERS``, and the same name in :data:`WEIGHTINGS` / :data:`SAMPLERS` below with the config
   section its knobs live in (a new section is a ``Section`` of ``protocol/config.py``; it is validated
   only for the methods whose parts read it). A sampler whose draws depend on the last update (priorities)
   says so itself (``Sampler.draws_after_each_update``) and takes what it needs from each update.

The tests of ``tests/test_methods.py`` check that every name an entry gives is registered on both sides.
"""

from __future__ import annotations

import dataclasses

QUERIES = ("none", "takeover", "watch", "demo")

OBJECTIVES = ("td", "imitation")
"""What the learner trains: ``td``, the DDQN on eq. 6 (plus the imitation term where ``imitation``);
``imitation``, a softmax policy by cross-entropy on the expert's rows alone (``learner/imitation.py``)."""

WEIGHTINGS: dict[str, str | None] = {"uniform": None, "eq5": None, "udwer": "udwer"}
"""Every weighting a method may name → the config section it reads (None: it has no knobs). Its class is
registered under the same name in ``learner.weighting.WEIGHTINGS``."""

SAMPLERS: dict[str, str | None] = {"uniform": None, "expert_share": "udwer", "prioritized": "phil", "expert_only": None}
"""Every sampler a method may name → the config section it reads; its class is in ``learner.sampling.SAMPLERS``."""


@dataclasses.dataclass(frozen=True)
class Method:
    """One training method.

    :param name: the ``run.algo`` value.
    :param query: what the actor asks the expert: ``none`` (no expert), ``takeover`` (the agent hands
        control over at b ≥ λ, eq. 3) or ``watch`` (the expert sees every step and itself decides to
        take over, PHIL's supervisor) or ``demo`` (the expert flies a demonstration of ``[bc]`` steps from
        the run's start, and that is the run).
    :param weighting: the replay's loss weights (eq. 5 and variants), a key of :data:`WEIGHTINGS`.
    :param sampler: how a batch is drawn, a key of :data:`SAMPLERS`.
    :param imitation: the large-margin imitation term applies to the expert's rows (``td`` only).
    :param objective: what the learner trains, one of :data:`OBJECTIVES`.
    :param gate: who decides that the expert acts, which sets what a person pays (``protocol.cost``):
        ``robot`` (the agent asks: the steps flown and a reaction per handover, less where handovers
        come sooner after each other), ``human`` (the expert
        watches every step while the budget lasts: the steps it watched), ``demo`` (a person flies a
        demonstration: the steps flown and a reaction at each episode's start) or ``none`` (no expert).
    :param summary: one line for the command line's help and the report.
    """

    name: str
    query: str
    weighting: str
    sampler: str
    imitation: bool
    objective: str
    gate: str
    summary: str

    @property
    def uses_expert(self) -> bool:
        return self.query != "none"

    @property
    def sections(self) -> tuple[str, ...]:
        """The config sections this method's weighting, sampler and query read."""
        parts = (WEIGHTINGS[self.weighting], SAMPLERS[self.sampler], QUERY_SECTIONS.get(self.query))
        return tuple(dict.fromkeys(s for s in parts if s))


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("udwer", "takeover", "udwer", "expert_share", True, "td", "robot",
           "control transfer at b >= lambda, bounded uncertainty weights, the expert's share drawn per batch"),
    Method("eq5", "takeover", "eq5", "uniform", True, "td", "robot",
           "control transfer at b >= lambda, the paper's eq. 5 weights taken literally"),
    Method("uniform", "takeover", "uniform", "uniform", True, "td", "robot",
           "control transfer at b >= lambda, uniform replay"),
    Method("phil", "watch", "uniform", "prioritized", True, "td", "human",
           "PHIL-style: the expert watches every step and takes over in risky states; prioritised replay"),
    Method("ddqn", "none", "uniform", "uniform", False, "td", "none", "double DQN alone, no expert"),
    Method("bc", "demo", "uniform", "expert_only", False, "imitation", "demo",
           "behaviour cloning: the expert flies [bc] steps of whole episodes, the policy imitates them, no other steps"),
    Method("hgdagger", "watch", "uniform", "expert_only", False, "imitation", "human",
           "HG-DAgger: the expert watches every step and takes over in risky states (phil's gate); imitation only"),
    Method("thrifty", "takeover", "uniform", "expert_only", False, "imitation", "robot",
           "ThriftyDAgger-style: the agent asks at b >= lambda as udwer does; the policy imitates the expert only"),
)}

DEFAULT = "udwer"
"""The method a config that names none runs."""

QUERY_SECTIONS: dict[str, str] = {"demo": "bc"}
"""The config section a query reads (the demonstration's length and training)."""

PART_SECTIONS = frozenset(s for s in (*WEIGHTINGS.values(), *SAMPLERS.values(), *QUERY_SECTIONS.values()) if s)
"""The config sections that only the methods whose parts read them use."""


def method(name: str) -> Method:
    """The method called ``name``; ValueError naming the known ones otherwise."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r} (known: {', '.join(METHODS)})") from None


def without_expert() -> tuple[str, ...]:
    """The methods that ask no expert: what runs on an env no expert knows, or where none is wanted."""
    return tuple(name for name, m in METHODS.items() if not m.uses_expert)


def training(objective: str) -> tuple[str, ...]:
    """The methods whose learner trains ``objective`` (one of :data:`OBJECTIVES`)."""
    return tuple(name for name, m in METHODS.items() if m.objective == objective)
