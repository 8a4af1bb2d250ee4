"""How an episode ended, by the env's family: the rule (terminated, truncated, last reward) → outcome
that the training actors and the evaluator apply to every episode they play.

Outcomes are generic (``protocol.envs.OUTCOMES``): ``success``, ``failure``, ``terminated`` (the env ended
the episode and no rule says whether that was good) and ``timeout`` (truncated by the time limit). A
per-env rule refines them where the env's meaning is known; the learner and the report take the
outcome the actor sends.
"""

from __future__ import annotations

from collections.abc import Callable

from protocol.envs import family

OutcomeRule = Callable[[bool, bool, float], str]


def _generic(terminated: bool, truncated: bool, last_reward: float) -> str:
    return "terminated" if terminated else "timeout"


def _lunar_lander(terminated: bool, truncated: bool, last_reward: float) -> str:
    """Table 1 of the paper: ``success`` (win) is terminated with +100, the lander at rest; ``failure``
    (lose) is terminated with −100, a crash or out of bounds; ``timeout`` (overtime) is truncated at
    1000 steps."""
    if not terminated:
        return "timeout"
    return "success" if last_reward > 0 else "failure"


def _cartpole(terminated: bool, truncated: bool, last_reward: float) -> str:
    """The pole fell or the cart left the track (terminated), or it balanced to the time limit."""
    return "failure" if terminated else "success"


def _goal_reached(terminated: bool, truncated: bool, last_reward: float) -> str:
    """Acrobot, MountainCar: the episode terminates only when the goal is reached."""
    return "success" if terminated else "timeout"


RULES: dict[str, OutcomeRule] = {
    "LunarLander": _lunar_lander,
    "CartPole": _cartpole,
    "Acrobot": _goal_reached,
    "MountainCar": _goal_reached,
}


def outcome_rule(env_id: str) -> OutcomeRule:
    """The function (terminated, truncated, last reward) → outcome for ``env_id``."""
    return RULES.get(family(env_id), _generic)
