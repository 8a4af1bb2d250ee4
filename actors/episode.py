"""How an episode ended, as Table 1 of the paper counts it."""

from __future__ import annotations


def outcome(terminated: bool, last_reward: float) -> str:
    """``win``: terminated with a positive last reward (LunarLander: +100, lander at rest);
    ``lose``: terminated otherwise (LunarLander: −100, crash or out of bounds);
    ``overtime``: truncated by the time limit (LunarLander: 1000 steps)."""
    if not terminated:
        return "overtime"
    return "win" if last_reward > 0 else "lose"
