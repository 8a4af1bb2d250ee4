"""n-step returns formed in the actor (actors/nstep.py), against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from actors.nstep import NStepReturns
from protocol.messages import SOURCES, TRANSITION_COLUMNS

GAMMA = 0.9


def tags(t: int) -> dict:
    """Step t's other columns: b, source and episode depend on t, so each must ride with its own step."""
    return {"b": 0.1 * t, "source": t % len(SOURCES), "agent_action": 3, "policy_version": 7, "episode": t // 2}


def feed(returns: NStepReturns, rewards: list[float], end: str | None) -> list:
    out = []
    for t, r in enumerate(rewards):
        last = t == len(rewards) - 1
        out += returns.step(np.array([t], np.float32), t % 4, r, np.array([t + 1], np.float32),
                            last and end == "terminated", last and end == "truncated", tags(t))
    return out


def test_three_step_returns_inside_an_episode():
    out = feed(NStepReturns(3, GAMMA), [1.0, 2.0, 3.0, 4.0, 5.0], end=None)
    assert [float(t.obs[0]) for t in out] == [0.0, 1.0, 2.0]
    assert out[0].reward == pytest.approx(1 + 0.9 * 2 + 0.81 * 3)
    assert out[2].reward == pytest.approx(3 + 0.9 * 4 + 0.81 * 5)
    assert float(out[0].next_obs[0]) == 3.0 and float(out[2].next_obs[0]) == 5.0
    assert all(t.discount == pytest.approx(GAMMA**3) for t in out)
    assert out[1].b == pytest.approx(0.1) and out[1].source == 1 and out[2].source == 2
    assert out[1].action == 1 and out[1].agent_action == 3 and out[1].policy_version == 7
    assert [t.episode for t in out] == [0, 0, 1]
    assert all(t._fields == tuple(TRANSITION_COLUMNS) for t in out)


def test_termination_flushes_shorter_returns_without_bootstrap():
    out = feed(NStepReturns(3, GAMMA), [1.0, 2.0, 3.0, 4.0], end="terminated")
    assert len(out) == 4
    tail = out[1:]
    assert [t.reward for t in tail] == pytest.approx([2 + 0.9 * 3 + 0.81 * 4, 3 + 0.9 * 4, 4.0])
    assert [t.discount for t in tail] == pytest.approx([GAMMA**3, GAMMA**2, GAMMA])
    assert all(t.terminated and not t.truncated for t in tail)
    assert all(float(t.next_obs[0]) == 4.0 for t in tail)
    assert [t.source for t in out] == [0, 1, 2, 3] and [t.b for t in out] == pytest.approx([0.0, 0.1, 0.2, 0.3])
    assert not out[0].terminated and float(out[0].next_obs[0]) == 3.0


def test_truncation_keeps_bootstrapping_from_the_last_state():
    out = feed(NStepReturns(2, GAMMA), [1.0, 1.0, 1.0], end="truncated")
    assert len(out) == 3
    assert out[-1].truncated and not out[-1].terminated and out[-1].discount == pytest.approx(GAMMA)


def test_flush_mid_episode_and_one_step_is_the_plain_tuple():
    returns = NStepReturns(4, GAMMA)
    assert feed(returns, [1.0, 2.0], end=None) == []
    out = returns.flush(np.array([2.0], np.float32))
    assert [t.reward for t in out] == pytest.approx([1 + 0.9 * 2, 2.0])
    assert not any(t.terminated or t.truncated for t in out)
    one = feed(NStepReturns(1, GAMMA), [5.0, 6.0], end=None)
    assert [t.reward for t in one] == [5.0, 6.0] and all(t.discount == pytest.approx(GAMMA) for t in one)
    with pytest.raises(ValueError):
        NStepReturns(0, GAMMA)
