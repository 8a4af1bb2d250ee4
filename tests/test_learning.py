"""A fixed-seed ``udwer run`` long enough to learn: the greedy agent alone must clearly beat random play."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from conftest import run_udwer

pytestmark = pytest.mark.system


def random_policy_return(episodes: int, seed: int) -> float:
    env = gym.make("LunarLander-v3")
    env.action_space.seed(seed)
    total = 0.0
    for i in range(episodes):
        env.reset(seed=seed + i)
        done = False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
    env.close()
    return total / episodes


def test_udwer_learns_lunar_lander(tmp_path, endpoint, run_id):
    """A single greedy snapshot of DQN swings by ±150 between weight versions, so the claim is about the
    periodic evaluations: the best is far above random play and the last is still clearly above it."""
    run_dir = tmp_path / "run"
    result, summary, leftover = run_udwer(
        ["run", "--steps", "30000", "--seed", "0", "--listen", endpoint, "--run-id", run_id,
         "--run-dir", str(run_dir), "--no-progress", "--set", "run.stop_when_solved=false",
         "--set", "eval.episodes=20", "--set", "eval.screen_episodes=0", "--set", "eval.every_steps=5000"],
        run_dir, timeout=900)
    assert result.returncode == 0, result.stdout
    assert leftover == []
    random_return = random_policy_return(20, seed=12345)
    assert random_return < -100
    evals = summary["evals"]
    assert len(evals) >= 5 and all(e["episodes"] == 20 for e in evals)
    best = max(e["mean_return"] for e in evals)
    assert best > random_return + 150, (evals, random_return)
    assert summary["final_eval"]["mean_return"] > random_return + 50, (summary["final_eval"], random_return)
    returns = np.array([json.loads(line)["ret"] for line in (run_dir / "episodes.jsonl").read_text().splitlines()])
    assert returns[-10:].mean() > returns[:10].mean() + 100
