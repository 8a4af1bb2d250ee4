"""What every role knows of an environment: making it (checked), its shape and rate, its family, the
outcomes an episode can have and what "solved" means.

The outcomes are a vocabulary on the wire (``EpisodeSummary.outcome``, ``EvalResult.outcomes``): the
actors classify each episode they play (``actors/outcomes.py``), the learner and the report count
what they are sent.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import gymnasium as gym

DEFAULT_RENDER_FPS = 50.0

OUTCOMES = ("success", "failure", "terminated", "timeout")


def family(env_id: str) -> str:
    """``"LunarLander"`` for ``"LunarLander-v3"``: the name without namespace and version."""
    return env_id.rsplit("/", 1)[-1].split("-v", 1)[0]


def is_lunar_lander(env_id: str) -> bool:
    """Whether ``env_id`` is discrete LunarLander (any version or namespace), the env the expert's
    programs and the operator page's scene know."""
    return family(env_id) == "LunarLander"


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
