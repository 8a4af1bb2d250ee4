"""protocol.envs and actors.outcomes: how each env family's episodes end, and what "solved" means (and that
the expert's heuristic pilot knows LunarLander only)."""

from __future__ import annotations

import numpy as np
import pytest

from actors.outcomes import outcome_rule
from expert_service.lunar_lander import heuristic_pilot
from protocol.envs import OUTCOMES, family, is_lunar_lander, make_env, solve_threshold

# (env_id, terminated, truncated, last reward) → outcome
CASES = [
    ("LunarLander-v3", True, False, 100.0, "success"),          # at rest on the ground
    ("LunarLander-v3", True, False, 100.0 + 3.5, "success"),    # the +100 with the last step's shaping
    ("LunarLander-v3", True, False, -100.0, "failure"),         # crashed or flew off
    ("LunarLander-v3", True, False, -100.0 + 7.0, "failure"),
    ("LunarLander-v3", False, True, 2.0, "timeout"),            # the 1000-step limit
    ("LunarLander-v3", False, True, -100.0, "timeout"),         # truncated counts as a timeout whatever the reward
    ("CartPole-v1", True, False, 1.0, "failure"),               # the pole fell
    ("CartPole-v1", False, True, 1.0, "success"),               # balanced to the time limit
    ("Acrobot-v1", True, False, 0.0, "success"),                # swung above the bar
    ("Acrobot-v1", False, True, -1.0, "timeout"),
    ("MountainCar-v0", True, False, -1.0, "success"),
    ("MountainCar-v0", False, True, -1.0, "timeout"),
    ("Pendulum-v1", True, False, 5.0, "terminated"),            # no rule known: generic outcomes
    ("Pendulum-v1", False, True, 5.0, "timeout"),
    ("MyCompany/Warehouse-v2", True, False, 100.0, "terminated"),
]


@pytest.mark.parametrize("env_id,terminated,truncated,last_reward,expected", CASES)
def test_outcome_rules(env_id, terminated, truncated, last_reward, expected):
    assert outcome_rule(env_id)(terminated, truncated, last_reward) == expected
    assert expected in OUTCOMES


def test_family_drops_namespace_and_version():
    assert family("LunarLander-v3") == "LunarLander"
    assert family("gymnasium/CartPole-v1") == "CartPole"
    assert family("ALE/Pong-v5") == "Pong"
    assert outcome_rule("some/CartPole-v1")(True, False, 1.0) == "failure"


@pytest.mark.parametrize("env_id,threshold", [("LunarLander-v3", 200), ("CartPole-v1", 475), ("Acrobot-v1", -100)])
def test_solve_threshold_comes_from_the_env_spec(env_id, threshold):
    assert solve_threshold(env_id, None) == threshold


def test_a_configured_solve_threshold_wins():
    assert solve_threshold("LunarLander-v3", 150.0) == 150.0
    assert solve_threshold("CartPole-v1", 0.0) == 0.0          # zero is a value, not "unset"
    assert solve_threshold("Acrobot-v1", -250.0) == -250.0
    assert solve_threshold("Pendulum-v1", None) is None        # the spec has none: never solved


def test_lunar_lander_is_named_and_other_envs_are_refused():
    assert is_lunar_lander("LunarLander-v3")
    assert is_lunar_lander("gymnasium/LunarLander-v3")
    assert not is_lunar_lander("LunarLanderContinuous-v3")
    assert not is_lunar_lander("CartPole-v1")
    with pytest.raises(ValueError, match="the heuristic pilot knows LunarLander only, not CartPole-v1"):
        heuristic_pilot("CartPole-v1")
    assert heuristic_pilot("gymnasium/LunarLander-v3")(np.zeros(8, np.float32)) in range(4)


def play(env, policy, seed: int) -> tuple[bool, bool, float, int]:
    """One episode; (terminated, truncated, last reward, length)."""
    obs, _ = env.reset(seed=seed)
    steps = 0
    while True:
        obs, reward, terminated, truncated, _ = env.step(policy(obs))
        steps += 1
        if terminated or truncated:
            return terminated, truncated, float(reward), steps


def test_the_lunar_lander_rule_reads_the_real_env():
    """The heuristic pilot lands (success); a lander that never fires an engine crashes (failure)."""
    env = make_env("LunarLander-v3")
    rule = outcome_rule("LunarLander-v3")
    pilot = heuristic_pilot("LunarLander-v3")
    landed = play(env, pilot, seed=3)
    assert landed[0] and rule(*landed[:3]) == "success"
    crashed = play(env, lambda obs: 0, seed=3)
    assert crashed[0] and rule(*crashed[:3]) == "failure"
    env.close()


def test_the_cartpole_rule_reads_the_real_env():
    rule = outcome_rule("CartPole-v1")
    env = make_env("CartPole-v1")
    fell = play(env, lambda obs: 0, seed=0)                     # always push left: the pole falls
    assert fell[0] and rule(*fell[:3]) == "failure"
    env.close()
    short = make_env("CartPole-v1", max_episode_steps=5)
    held = play(short, lambda obs: int(obs[2] > 0), seed=0)     # push toward the lean: balanced for 5 steps
    assert held[1] and not held[0] and held[3] == 5 and rule(*held[:3]) == "success"
    short.close()


def test_make_env_refuses_what_udwer_cannot_drive():
    with pytest.raises(ValueError, match="discrete action space"):
        make_env("Pendulum-v1")
