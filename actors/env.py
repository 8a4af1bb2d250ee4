"""Making the gymnasium env an actor plays, refusing what udwer cannot drive."""

from __future__ import annotations

import gymnasium as gym


def make_env(env_id: str, **kwargs) -> gym.Env:
    """``gym.make(env_id)``, checked: udwer needs discrete actions and a flat Box observation."""
    env = gym.make(env_id, **kwargs)
    if not isinstance(env.action_space, gym.spaces.Discrete):
        raise ValueError(f"{env_id}: udwer needs a discrete action space, got {env.action_space}")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        raise ValueError(f"{env_id}: udwer needs a flat Box observation space, got {env.observation_space}")
    return env
