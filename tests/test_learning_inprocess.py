"""Learning in one process through the processes' own code: the whole job on the in-memory bus (lanes,
outbox, acks, credits, rate limiter, evaluator, expert service, learner, run log); the greedy agent clearly
beats random play."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from actors.evaluator import play_greedy
from actors.outcomes import outcome_rule
from actors.policy import NumpyQNetwork
from deploy.play import load_policy
from deploy.simulate import MemoryRun
from learner.core import LearnerCore
from learner.durable import read_checkpoint
from learner.network import QNetwork
from protocol.config import load_config
from protocol.envs import make_env


def random_returns(env_id: str, episodes: int, seed: int) -> np.ndarray:
    env = make_env(env_id)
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


@pytest.mark.parametrize("layer_norm", [False, pytest.param(True, marks=pytest.mark.simulation)],
                         ids=["plain", "layer_norm"])
def test_udwer_learns_lunar_lander_in_one_process_on_the_memory_bus(tmp_path, layer_norm):
    """6,000 env steps with the heuristic expert: the best of three greedy evaluations by the evaluator
    (10 episodes each, a snapshot of DQN swings a lot) is 100 above random play, nothing is lost or
    duplicated, and the expert's rows reached the replay. The final evaluation plays the weights of the
    best full one (the final weights' own included) again, and those are ``checkpoints/best.ckpt``.
    With LayerNorm in the network too, and the final checkpoint then plays as the learner's network;
    that second whole job is marked ``simulation`` (``make test-fast`` runs the default network's, the
    LayerNorm blocks have their unit tests)."""
    cfg = load_config(None, ["network.hidden=[64, 64]", "run.seed=0", "run.steps=6000", "run.stop_when_solved=false",
                             "eval.every_steps=2000", "eval.episodes=10", "eval.screen_episodes=0",
                             f"network.layer_norm={str(layer_norm).lower()}"])
    summary = MemoryRun(cfg, "learn", tmp_path / "run").run()
    assert summary["status"] == "ok" and summary["bus"] == "memory"
    evals = [json.loads(line) for line in (tmp_path / "run" / "evals.jsonl").read_text().splitlines()]
    candidates = [e for e in evals if not e["final"]]
    assert [e["env_steps"] for e in candidates] == [2000, 4000, 6000, 6000]
    assert candidates[-1]["weight_version"] == summary["weight_version"] and summary["last_eval"] == candidates[-1]
    best = max(candidates, key=lambda e: e["mean_return"])
    final = summary["final_eval"]
    assert evals[-1] == final and final["weight_version"] == best["weight_version"] == summary["best_eval"]["weight_version"]
    assert final["env_steps"] == best["env_steps"] and final["episodes"] == 10
    delivered = read_checkpoint(tmp_path / "run" / "checkpoints" / "best.ckpt")
    assert delivered["eval"] == summary["best_eval"]
    replayed, _ = play_greedy(make_env(cfg.run.env_id), load_policy(tmp_path / "run", cfg, "best", 8, 4), 10,
                              cfg.actor_seed(-1) + 10_000 * len(candidates), outcome_rule(cfg.run.env_id))
    assert float(replayed.mean()) == pytest.approx(final["mean_return"], abs=1e-3)
    baseline = random_returns(cfg.run.env_id, 10, seed=12345).mean()
    assert baseline < -100
    assert max(e["mean_return"] for e in evals) > baseline + 100, (evals, baseline)
    t = summary["transitions"]
    assert t["sent"] == t["stored"] == summary["env_steps"] == 6000 and t["lost"] == t["duplicated"] == 0
    assert summary["learner_updates"] > 4000
    assert 0 < summary["steps_by_source"]["heuristic"] == summary["expert_steps"] == summary["expert"]["answers"]
    assert summary["episodes"] == summary["episode_summaries"]["finished"] > 0
    policy = load_policy(tmp_path / "run", cfg, "final", 8, 4)
    assert len(policy.layers) == 3 and all((layer.gain is not None) is layer_norm for layer in policy.layers[:-1])
    state = read_checkpoint(tmp_path / "run" / "checkpoints" / "final.ckpt")
    net = QNetwork(8, 4, [64, 64], cfg.network.dropout, layer_norm)
    net.load_state_dict(state["online"])
    obs = np.random.default_rng(0).normal(size=(5, 8)).astype(np.float32)
    with torch.no_grad():
        np.testing.assert_allclose(policy.q_values(obs), net.eval()(torch.from_numpy(obs)).numpy(), atol=1e-4, rtol=1e-5)


def test_play_greedy_counts_outcomes_by_the_env_rule():
    cfg = load_config(None, ["network.hidden=[8]", 'run.env_id="CartPole-v1"', 'run.algo="ddqn"'])
    w = LearnerCore(cfg, 4, 2).weights()
    returns, counts = play_greedy(make_env(cfg.run.env_id), NumpyQNetwork(w.params, w.dropout), 5, 0,
                                  outcome_rule(cfg.run.env_id))
    assert counts["success"] + counts["failure"] == 5 and counts["timeout"] == counts["terminated"] == 0
    assert counts["success"] == int((returns >= 500).sum())


def imitation_run(tmp_path, algo: str, steps: int, *overrides: str) -> dict:
    """A job of an imitation baseline on the memory bus, its final greedy evaluation 10 episodes."""
    cfg = load_config(None, [f"run.algo={algo}", "network.hidden=[64, 64]", "run.seed=0", "learner.lr=1e-3",
                             f"run.steps={steps}", "run.stop_when_solved=false", "eval.every_steps=100000",
                             "eval.episodes=10", "eval.screen_episodes=0", *overrides])
    summary = MemoryRun(cfg, algo, tmp_path / algo).run()
    assert summary["status"] == "ok"
    return summary


@pytest.mark.parametrize("algo", [pytest.param("thrifty", marks=pytest.mark.simulation), "hgdagger"])
def test_an_imitation_baseline_learns_lunar_lander_from_the_experts_rows_alone(tmp_path, algo):
    """2,500 env steps, one update per two: the final greedy policy (10 episodes) averages above 0 (random
    play about −180; measured on this seed: hgdagger 49, the memory bus repeating it exactly) from imitation
    alone (no TD, no margin). thrifty's run is marked ``simulation``: its gate (b >= lambda) is udwer's, whose
    learning run the fast layer has, and its objective is hgdagger's."""
    summary = imitation_run(tmp_path, algo, 2500, "learner.updates_per_insert=0.5")
    assert 0 < summary["expert_steps"] < 2500 and summary["learner_updates"] >= 750
    assert summary["final_eval"]["mean_return"] > 0, summary["final_eval"]


def test_bc_clones_a_demonstration_of_whole_expert_episodes_and_takes_no_other_step(tmp_path):
    """1,000 steps of the heuristic pilot in whole episodes from the start (the last one cut), then 1,500
    updates at once before the final evaluation: the clone averages above 50 (measured in process: 150)."""
    summary = imitation_run(tmp_path, "bc", 150_000, "bc.steps=1000", "bc.updates=1500")
    assert summary["env_steps"] == summary["expert_steps"] == 1000 and summary["learner_updates"] == 1500
    cost = summary["human_cost"]
    assert cost["gate"] == "demo" and cost["run"]["handovers"] == summary["handovers"] == summary["episodes"] + 1
    assert cost["run"]["attended"] == 1000 + 50 * summary["handovers"]
    assert summary["final_eval"]["mean_return"] > 50, summary["final_eval"]
