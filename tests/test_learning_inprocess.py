"""Learning through the cores alone (no bus, one process): the greedy agent clearly beats random play."""

from __future__ import annotations

import numpy as np
import pytest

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


def imitation_run(algo: str, steps: int, *overrides: str) -> InProcessRun:
    cfg = load_config(None, [f"run.algo={algo}", "network.hidden=[64, 64]", "run.seed=0", "learner.lr=1e-3", *overrides])
    run = InProcessRun(cfg)
    run.run(steps)
    run.finish()
    return run


@pytest.mark.parametrize("algo", ["thrifty", "hgdagger"])
def test_an_imitation_baseline_learns_lunar_lander_from_the_experts_rows_alone(algo):
    """2,500 env steps, one update per two: the greedy policy (10 episodes) averages above 50 (random play
    about −180; measured: thrifty 190, hgdagger 118), and every update drew only the expert's rows."""
    run = imitation_run(algo, 2500, "learner.updates_per_insert=0.5")
    core = run.learner
    assert 0 < run.actor.expert_steps < 2500 and core.ddqn.updates == 750
    assert core.last_stats["imitation_rows"] == core.cfg.learner.batch_size
    assert run.greedy_returns(10).mean() > 50


def test_bc_clones_a_demonstration_of_whole_expert_episodes_and_takes_no_other_step():
    """1,000 steps of the heuristic pilot in whole episodes from the start (4 of them, the last cut), then
    1,500 updates at once: the clone averages above 50 over 10 greedy episodes (measured: 150)."""
    run = imitation_run("bc", 1000, "bc.updates=1500")
    assert run.cfg.step_budget == 1000 and run.actor.steps == run.actor.expert_steps == 1000
    assert run.actor.handovers == len(run.episodes) + 1
    core = run.learner
    assert core.replay.size == 1000 and core.replay.expert[:1000].all() and core.ddqn.updates == 1500
    assert run.greedy_returns(10).mean() > 50
