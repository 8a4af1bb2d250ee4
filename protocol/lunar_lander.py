"""Everything udwer knows about LunarLander alone: the win rule, the heuristic pilot, PHIL's danger test.

Other envs are refused by the pilot with a message that says so; their outcomes come from
``protocol.envs``.
"""

from __future__ import annotations

from collections.abc import Callable
from types import SimpleNamespace

import numpy as np

FAMILY = "LunarLander"


def outcome(terminated: bool, truncated: bool, last_reward: float) -> str:
    """Table 1 of the paper: ``success`` (win) is terminated with +100, the lander at rest; ``failure``
    (lose) is terminated with −100, a crash or out of bounds; ``timeout`` (overtime) is truncated at
    1000 steps."""
    if not terminated:
        return "timeout"
    return "success" if last_reward > 0 else "failure"


def is_lunar_lander(env_id: str) -> bool:
    return env_id.rsplit("/", 1)[-1].startswith(FAMILY + "-")


def require(env_id: str, what: str) -> None:
    """Raise ValueError unless ``env_id`` is a LunarLander id: ``what`` knows no other env."""
    if not is_lunar_lander(env_id):
        raise ValueError(f"{what} knows LunarLander only, not {env_id}")


def heuristic_pilot(env_id: str) -> Callable[[np.ndarray], int]:
    """gymnasium's hand-written discrete LunarLander controller, a near-optimal pilot: obs → action."""
    require(env_id, "the heuristic pilot")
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
