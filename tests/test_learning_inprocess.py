"""Learning through the cores alone (no bus, one process): the greedy agent clearly beats random play."""

from __future__ import annotations

import numpy as np

from actors.evaluator import play_greedy
from actors.policy import NumpyQNetwork
from deploy.inprocess import InProcessRun
from protocol.config import load_config


def random_returns(run: InProcessRun, episodes: int, seed: int) -> np.ndarray:
    env = run.env
    env.action_space.seed(seed)
    out = np.zeros(episodes)
    for i in range(episodes):
        env.reset(seed=seed + i)
        done = False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            out[i] += float(reward)
            done = terminated or truncated
    return out


def test_udwer_cores_learn_lunar_lander_in_process():
    """6,000 env steps with the heuristic expert: the best of three greedy snapshots (10 episodes each,
    a snapshot of DQN swings a lot) is 100 above random play, and the expert's rows reached the replay."""
    cfg = load_config(None, ["network.hidden=[64, 64]", "run.seed=0"])
    run = InProcessRun(cfg)
    snapshots = []
    for _ in range(3):
        run.run(2000)
        snapshots.append(run.greedy_returns(10).mean())
    run.finish()
    baseline = random_returns(run, 10, seed=12345).mean()
    assert baseline < -100
    assert max(snapshots) > baseline + 100, (snapshots, baseline)
    core = run.learner
    assert core.replay.inserted == 6000 and core.ddqn.updates > 4000
    assert 0 < core.steps_by_source["heuristic"] == int(core.replay.expert[: core.replay.size].sum())
    assert run.actor.expert_steps == core.expert_steps
    assert all(e.outcome in ("success", "failure", "timeout") for e in run.episodes)


def test_play_greedy_counts_outcomes_by_the_env_rule():
    cfg = load_config(None, ["network.hidden=[8]", 'run.env_id="CartPole-v1"', 'run.algo="ddqn"'])
    run = InProcessRun(cfg)
    w = run.learner.weights()
    returns, counts = play_greedy(run.env, NumpyQNetwork(w.params, w.dropout), 5, 0, run.actor.outcome)
    assert counts["success"] + counts["failure"] == 5 and counts["timeout"] == counts["terminated"] == 0
    assert counts["success"] == int((returns >= 500).sum())
