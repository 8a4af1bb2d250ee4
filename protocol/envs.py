"""What udwer knows about an environment: making it (checked), its shape and rate, how its episodes end
and what "solved" means.

Outcomes are generic: ``success``, ``failure``, ``terminated`` (the env ended the episode and no rule
says whether that was good) and ``timeout`` (truncated by the time limit). A per-env rule refines them
where the env's meaning is known. Every role reads the same rule, so an episode is counted the same way
by the actor that played it, the learner that logs it and the report.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import gymnasium as gym

from protocol import lunar_lander

DEFAULT_RENDER_FPS = 50.0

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


class EnvFacts(NamedTuple):
    """What every role needs to know of an env: observation size, number of actions, frames per second."""

    obs_dim: int
    n_actions: int
    render_fps: float


def facts(env: gym.Env) -> EnvFacts:
    """The facts of ``env``; ValueError unless udwer can drive it (discrete actions, flat Box observation)."""
    name = env.spec.id if env.spec else type(env).__name__
    if not isinstance(env.action_space, gym.spaces.Discrete):
        raise ValueError(f"{name}: udwer needs a discrete action space, got {env.action_space}")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        raise ValueError(f"{name}: udwer needs a flat Box observation space, got {env.observation_space}")
    return EnvFacts(int(env.observation_space.shape[0]), int(env.action_space.n),
                    float(env.metadata.get("render_fps") or DEFAULT_RENDER_FPS))


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """``gym.make(env_id, **kwargs)``, refused (ValueError) unless udwer can drive it."""
    env = gym.make(env_id, **kwargs)
    try:
        facts(env)
    except ValueError:
        env.close()
        raise
    return env


def env_facts(env_id: str) -> EnvFacts:
    """The facts of ``env_id``, from an env made and closed for the purpose."""
    env = make_env(env_id)
    try:
        return facts(env)
    finally:
        env.close()


def solve_threshold(env_id: str, configured: float | None) -> float | None:
    """The mean greedy return that counts as solved: ``configured`` if set, else the env spec's
    ``reward_threshold`` (LunarLander 200, CartPole-v1 475, Acrobot-v1 −100); None if neither says."""
    if configured is not None:
        return configured
    threshold = gym.spec(env_id).reward_threshold
    return None if threshold is None else float(threshold)
