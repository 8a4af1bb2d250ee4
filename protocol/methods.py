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

QUERIES = ("none", "takeover", "watch")

WEIGHTINGS: dict[str, str | None] = {"uniform": None, "eq5": None, "udwer": "udwer"}
"""Every weighting a method may name → the config section it reads (None: it has no knobs). Its class is
registered under the same name in ``learner.weighting.WEIGHTINGS``."""

SAMPLERS: dict[str, str | None] = {"uniform": None, "expert_share": "udwer", "prioritized": "phil"}
"""Every sampler a method may name → the config section it reads; its class is in ``learner.sampling.SAMPLERS``."""


@dataclasses.dataclass(frozen=True)
class Method:
    """One training method.

    :param name: the ``run.algo`` value.
    :param query: what the actor asks the expert: ``none`` (no expert), ``takeover`` (the agent hands
        control over at b ≥ λ, eq. 3) or ``watch`` (the expert sees every step and itself decides to
        take over, PHIL's supervisor).
    :param weighting: the replay's loss weights (eq. 5 and variants), a key of :data:`WEIGHTINGS`.
    :param sampler: how a batch is drawn, a key of :data:`SAMPLERS`.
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
    imitation: bool
    gate: str
    summary: str

    @property
    def uses_expert(self) -> bool:
        return self.query != "none"

    @property
    def sections(self) -> tuple[str, ...]:
        """The config sections this method's weighting and sampler read."""
        return tuple(dict.fromkeys(s for s in (WEIGHTINGS[self.weighting], SAMPLERS[self.sampler]) if s))


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("udwer", "takeover", "udwer", "expert_share", True, "robot",
           "control transfer at b >= lambda, bounded uncertainty weights, the expert's share drawn per batch"),
    Method("eq5", "takeover", "eq5", "uniform", True, "robot",
           "control transfer at b >= lambda, the paper's eq. 5 weights taken literally"),
    Method("uniform", "takeover", "uniform", "uniform", True, "robot",
           "control transfer at b >= lambda, uniform replay"),
    Method("phil", "watch", "uniform", "prioritized", True, "human",
           "PHIL-style: the expert watches every step and takes over in risky states; prioritised replay"),
    Method("ddqn", "none", "uniform", "uniform", False, "none", "double DQN alone, no expert"),
)}

DEFAULT = "udwer"
"""The method a config that names none runs."""

PART_SECTIONS = frozenset(s for s in (*WEIGHTINGS.values(), *SAMPLERS.values()) if s)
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
