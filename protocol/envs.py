"""What udwer knows about an environment: how its episodes end and what "solved" means.

Outcomes are generic: ``success``, ``failure``, ``terminated`` (the env ended the episode and no rule
says whether that was good) and ``timeout`` (truncated by the time limit). A per-env rule refines them
where the env's meaning is known. Every role reads the same rule, so an episode is counted the same way
by the actor that played it, the learner that logs it and the report.
"""

from __future__ import annotations

from collections.abc import Callable

from protocol import lunar_lander

OUTCOMES = ("success", "failure", "terminated", "timeout")

OutcomeRule = Callable[[bool, bool, float], str]


def _generic(terminated: bool, truncated: bool, last_reward: float) -> str:
    return "terminated" if terminated else "timeout"


def _cartpole(terminated: bool, truncated: bool, last_reward: float) -> str:
    """The pole fell or the cart left the track (terminated), or it balanced to the time limit."""
    return "failure" if terminated else "success"


def _goal_reached(terminated: bool, truncated: bool, last_reward: float) -> str:
    """Acrobot, MountainCar: the episode terminates only when the goal is reached."""
    return "success" if terminated else "timeout"


RULES: dict[str, OutcomeRule] = {
    "LunarLander": lunar_lander.outcome,
    "CartPole": _cartpole,
    "Acrobot": _goal_reached,
    "MountainCar": _goal_reached,
}


def family(env_id: str) -> str:
    """``"LunarLander"`` for ``"LunarLander-v3"``: the name without namespace and version."""
    return env_id.rsplit("/", 1)[-1].split("-v", 1)[0]


def outcome_rule(env_id: str) -> OutcomeRule:
    """The function (terminated, truncated, last reward) → outcome for ``env_id``."""
    return RULES.get(family(env_id), _generic)


def solve_threshold(env_id: str, configured: float | None) -> float | None:
    """The mean greedy return that counts as solved: ``configured`` if set, else the env spec's
    ``reward_threshold`` (LunarLander 200, CartPole-v1 475, Acrobot-v1 −100); None if neither says."""
    if configured is not None:
        return configured
    import gymnasium

    threshold = gymnasium.spec(env_id).reward_threshold
    return None if threshold is None else float(threshold)
