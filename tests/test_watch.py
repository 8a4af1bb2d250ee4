"""A real ``udwer run`` seen afterwards: its TensorBoard events read back with TensorBoard's own reader, and
``udwer play`` on its weights replaying the evaluation actor's own episodes."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys

import imageio.v2 as imageio
import numpy as np
import pytest
from board_events import read_board, values
from conftest import SMALL_RUN, run_udwer

from actors.evaluator import play_greedy
from actors.outcomes import outcome_rule
from actors.policy import NumpyQNetwork
from deploy.launcher import free_endpoint
from learner.durable import read_checkpoint
from learner.network import QNetwork
from protocol.config import load_config
from protocol.envs import make_env

pytestmark = pytest.mark.system

STEPS = 2000
EPISODE_LINE = re.compile(r"episode (\d+) \(seed (\d+)\): return (-?[\d.]+), (\w+), (\d+) steps")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A short run whose only evaluations are at the end: the final weights' own, from the evaluator's first
    seed, then the final one, which plays the best of them (here: those weights) again on the next seeds."""
    run_dir = tmp_path_factory.mktemp("watch") / "run"
    result, summary, leftover = run_udwer(
        ["run", "--steps", str(STEPS), "--seed", "2", "--listen", free_endpoint(), "--run-id", "watch-test",
         "--run-dir", str(run_dir), "--no-progress", *SMALL_RUN, "--set", "eval.every_steps=100000"], run_dir, timeout=300)
    assert result.returncode == 0, result.stdout
    assert leftover == []
    return run_dir, summary


def test_tensorboard_holds_every_parts_scalars(run):
    run_dir, summary = run
    parts = read_board(run_dir / "tb")
    assert sorted(parts) == [".", "actor-0", "expert-0"]

    learner = parts["."]
    for tag in ("loss", "td_error", "q_mean", "updates_per_s", "replay_fill", "weight_version"):
        assert learner[f"learner/{tag}"], tag
    assert all(math.isfinite(v) and v >= 0 for v in values(learner["learner/loss"]) + values(learner["learner/td_error"]))
    assert max(values(learner["learner/updates_per_s"])) > 0
    versions = values(learner["learner/weight_version"])
    assert versions == sorted(versions) and versions[-1] == summary["weight_version"]
    capacity = summary["config"]["learner"]["buffer_size"]
    assert learner["learner/replay_fill"][-1] == (STEPS, pytest.approx(STEPS / capacity))
    steps = [s for s, _ in learner["learner/env_steps"]]
    assert steps == sorted(steps) and steps[-1] == STEPS

    actor = parts["actor-0"]
    episodes = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines()]
    assert actor["episode/return"] == [(e["learner_env_steps"], pytest.approx(e["ret"], abs=1e-3)) for e in episodes]
    assert values(actor["episode/length"]) == [e["length"] for e in episodes]
    assert sum(values(actor["episode/success"])) == summary["outcomes"]["success"]
    assert all(0 <= v <= 1 for v in values(actor["episode/expert_share"]) + values(actor["actor/expert_share"]))
    assert all(v >= 0 for v in values(actor["actor/b_mean"])) and max(values(actor["actor/b_max"])) > 0
    assert actor["actor/lambda"] and values(actor["actor/env_steps"])[-1] <= STEPS

    final = json.loads((run_dir / "evals.jsonl").read_text().splitlines()[-1])
    assert final["final"]
    assert learner["eval_final/mean_return"] == [(STEPS, pytest.approx(final["mean_return"], abs=1e-3))]
    answers = values(parts["expert-0"]["expert/answers"])
    assert answers == sorted(answers) and 0 < answers[-1] <= summary["expert_steps"] + 64


def test_play_replays_the_evaluations_of_the_final_and_the_delivered_weights(run, tmp_path):
    run_dir, _ = run
    cfg = load_config(str(run_dir / "config.json"))
    out = tmp_path / "agent.gif"
    result = subprocess.run([sys.executable, "-m", "deploy.cli", "play", str(run_dir), "--weights", "final",
                             "--episodes", str(cfg.eval.episodes), "--out", str(out)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    lines = [EPISODE_LINE.fullmatch(line) for line in result.stdout.splitlines()[:-1]]
    assert all(lines) and len(lines) == cfg.eval.episodes, result.stdout
    printed = np.array([float(m[3]) for m in lines])
    assert [int(m[2]) for m in lines] == [cfg.actor_seed(-1) + i for i in range(cfg.eval.episodes)]

    # the evaluation actor's own evaluation of the final weights, played in its process from the weights it was sent
    own, final = map(json.loads, (run_dir / "evals.jsonl").read_text().splitlines())
    assert not own["final"] and final["final"] and own["weight_version"] == final["weight_version"]
    assert float(printed.astype(np.float32).mean()) == pytest.approx(own["mean_return"], abs=2e-3)
    assert float(printed.astype(np.float32).std()) == pytest.approx(own["std_return"], abs=2e-3)
    assert {o: sum(m[4] == o for m in lines) for o in own["outcomes"]} == own["outcomes"]

    # the delivered weights (checkpoints/best.ckpt) on the evaluator's second block of seeds: the final evaluation
    delivered = subprocess.run([sys.executable, "-m", "deploy.cli", "play", str(run_dir), "--weights", "best",
                                "--episodes", str(cfg.eval.episodes), "--seed", str(cfg.actor_seed(-1) + 10_000),
                                "--out", str(tmp_path / "best.gif")], capture_output=True, text=True, timeout=120)
    assert delivered.returncode == 0, delivered.stderr
    replayed = [float(EPISODE_LINE.fullmatch(line)[3]) for line in delivered.stdout.splitlines()[:-1]]
    assert float(np.array(replayed, np.float32).mean()) == pytest.approx(final["mean_return"], abs=2e-3)

    # and the evaluator's code on the learner's final checkpoint, episode by episode
    online = read_checkpoint(run_dir / "checkpoints" / "final.ckpt")["online"]
    net = QNetwork(8, 4, cfg.network.hidden, cfg.network.dropout)
    net.load_state_dict(online)
    returns, _ = play_greedy(make_env(cfg.run.env_id), NumpyQNetwork(net.export(), cfg.network.dropout),
                             cfg.eval.episodes, cfg.actor_seed(-1), outcome_rule(cfg.run.env_id))
    np.testing.assert_allclose(printed, returns, atol=2e-3)

    clip = imageio.mimread(out, memtest=False)
    steps = sum(int(m[5]) + 1 for m in lines)
    assert 0 < len(clip) <= (steps + len(lines)) // 2 and clip[0].shape == (200, 300, 3)

    # the default, --weights solved: refused unless the short run happened to solve (over Zenoh a seed does not
    # repeat, and its final weights' 3 episodes can reach 200)
    solved = subprocess.run([sys.executable, "-m", "deploy.cli", "play", str(run_dir), "--out", str(tmp_path / "s.gif")],
                            capture_output=True, text=True, timeout=120)
    if run[1]["solved_at_env_steps"] is None:
        assert solved.returncode == 2 and "solved.ckpt does not exist" in solved.stderr
    else:
        assert solved.returncode == 0 and (run_dir / "checkpoints" / "solved.ckpt").exists(), solved.stderr
