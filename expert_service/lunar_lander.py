"""What the expert programs know of LunarLander alone: gymnasium's heuristic pilot and the simulated PHIL
supervisor's danger test. The config refuses either for another env when it loads (``protocol.config``)."""

from __future__ import annotations

from collections.abc import Callable
from types import SimpleNamespace

import numpy as np

from protocol.envs import is_lunar_lander


def heuristic_pilot(env_id: str) -> Callable[[np.ndarray], int]:
    """gymnasium's hand-written discrete LunarLander controller, a near-optimal pilot: obs → action.
    ValueError for another env: the pilot knows LunarLander only."""
    if not is_lunar_lander(env_id):
        raise ValueError(f"the heuristic pilot knows LunarLander only, not {env_id}")
    from gymnasium.envs.box2d.lunar_lander import heuristic

    env = SimpleNamespace(unwrapped=SimpleNamespace(continuous=False))
    return lambda obs: int(heuristic(env, obs))


def in_danger(obs: np.ndarray) -> bool:
    """The simulated PHIL supervisor's judgement of a state as risky.

    Risky: tilted (|angle| > 0.2 rad) or spinning (|angular velocity| > 0.4), drifting off the pad
    (|x| > 0.5), or close to the ground (y < 0.5) while falling fast (vertical speed < −0.3).
    """
    x, y, _, vy, angle, spin = (float(v) for v in obs[:6])
    return abs(angle) > 0.2 or abs(spin) > 0.4 or abs(x) > 0.5 or (y < 0.5 and vy < -0.3)
