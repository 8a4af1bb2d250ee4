"""What every role knows of LunarLander alone: its name and Table 1's win rule (each role counts an
episode's outcome the same way, and the config refuses an expert program that knows no other env).

The heuristic pilot and PHIL's danger test are the expert service's (``expert_service/lunar_lander.py``).
"""

from __future__ import annotations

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
