"""deploy.play: a run directory's saved weights fly the greedy agent into a clip, episode for episode as the
evaluation actor plays them."""

from __future__ import annotations

import json

import imageio.v2 as imageio
import numpy as np
import pytest

from actors.evaluator import play_greedy
from actors.outcomes import outcome_rule
from actors.policy import NumpyQNetwork
from deploy.cli import main
from deploy.play import load_policy, play
from deploy.report import write_report
from learner.core import LearnerCore
from learner.durable import write_checkpoint
from protocol.config import load_config, save_config
from protocol.envs import make_env

ENV = "CartPole-v1"


@pytest.fixture
def run_dir(tmp_path):
    """A run directory as ``udwer run`` leaves it: its config, and the learner's final and solved checkpoints
    (two different networks, so that a test sees which one played)."""
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    cfg = load_config(None, [f'run.env_id="{ENV}"', "run.algo=\"ddqn\"", "network.hidden=[16, 16]", "run.seed=4"])
    save_config(cfg, run / "config.json")
    final = LearnerCore(cfg, 4, 2)
    write_checkpoint(run / "checkpoints" / "final.ckpt", final.ddqn.state_dict())
    solved = LearnerCore(load_config(None, [f'run.env_id="{ENV}"', "run.algo=\"ddqn\"", "network.hidden=[16, 16]",
                                            "run.seed=5"]), 4, 2)
    write_checkpoint(run / "checkpoints" / "solved.ckpt", {"params": solved.ddqn.online.export(),
                                                                "dropout": cfg.network.dropout, "eval": {}})
    return run, cfg, final.ddqn.online.export(), solved.ddqn.online.export()


@pytest.mark.parametrize("weights", ["final", "solved"])
def test_play_flies_the_evaluators_episodes_into_an_mp4(run_dir, weights):
    path, cfg, final_params, solved_params = run_dir
    played = play(path, weights, episodes=2, seed=11)
    params = final_params if weights == "final" else solved_params
    returns, counts = play_greedy(make_env(ENV), NumpyQNetwork(params, cfg.network.dropout), 2, 11, outcome_rule(ENV))
    assert [e.ret for e in played.episodes] == pytest.approx(returns.tolist())
    assert played.seeds == [11, 12]
    assert {o: float(sum(e.outcome == o for e in played.episodes)) for o in counts} == counts
    assert played.out == path / f"play-{weights}.mp4"
    frames = [frame for frame in imageio.get_reader(played.out)]
    assert len(frames) == played.frames == sum(e.length + 1 for e in played.episodes)
    assert frames[0].shape == (400, 600, 3) and frames[0].std() > 0


@pytest.mark.parametrize("weights", ["final", "solved"])
def test_each_checkpoint_loads_its_own_network(run_dir, weights):
    path, cfg, final_params, solved_params = run_dir
    obs = np.random.default_rng(0).normal(size=(16, 4)).astype(np.float32)
    loaded = load_policy(path, cfg, weights, 4, 2).q_values(obs)
    expected = NumpyQNetwork(final_params if weights == "final" else solved_params, cfg.network.dropout).q_values(obs)
    np.testing.assert_allclose(loaded, expected, rtol=1e-6)
    with pytest.raises(ValueError, match="do not fit"):
        load_policy(path, cfg, weights, 6, 2)


def test_stills_span_the_first_episode(run_dir):
    path = run_dir[0]
    played = play(path, "final", episodes=1, out=path / "clip.gif", stills=4)
    length = played.episodes[0].length
    assert [t for t, _ in played.stills] == [round(k * length / 3) for k in range(4)]
    assert all(image.shape == (400, 600, 3) for _, image in played.stills)
    clip = imageio.mimread(path / "clip.gif")
    assert 1 <= len(clip) <= (length + 2) // 2 and clip[0].shape[:2] == (200, 300)


def test_the_cli_prints_each_episode_and_refuses_what_it_cannot_play(run_dir, tmp_path, capsys):
    path = run_dir[0]
    assert main(["play", str(path), "--weights", "final", "--episodes", "2", "--seed", "3",
                 "--out", str(tmp_path / "a.gif")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("episode 1 (seed 3): return ") and lines[1].startswith("episode 2 (seed 4): return ")
    assert lines[2].startswith("mean return ") and lines[2].endswith(f"frames in {tmp_path / 'a.gif'}")
    assert main(["play", str(path), "--out", str(tmp_path / "a.avi")]) == 2
    assert "expected a file ending in .mp4 or .gif" in capsys.readouterr().err
    (path / "checkpoints" / "solved.ckpt").unlink()
    assert main(["play", str(path)]) == 2
    assert "the run never solved the task); --weights final plays the other weights" in capsys.readouterr().err
    assert main(["play", str(tmp_path / "nowhere")]) == 2
    assert "holds no config.json" in capsys.readouterr().err
    assert main(["play", str(path), "--weights", "final", "--episodes", "0"]) == 2
    assert "--episodes 0: expected at least 1" in capsys.readouterr().err
    (path / "checkpoints" / "final.ckpt").write_bytes(b"not a checkpoint")
    assert main(["play", str(path), "--weights", "final"]) == 2
    assert "final.ckpt: truncated (16 bytes, no footer)" in capsys.readouterr().err


def test_the_report_shows_the_solved_agent(run_dir, tmp_path):
    path = run_dir[0]
    (path / "episodes.jsonl").write_text(json.dumps({"outcome": "success", "ret": 500.0, "expert_steps": 0, "length": 500,
                                                     "learner_env_steps": 500}) + "\n")
    (path / "summary.json").write_text(json.dumps({"status": "ok", "config": {"run": {"algo": "ddqn", "seed": 4}},
                                                   "solved_at_env_steps": 500, "final_eval": None, "expert_share": 0.0,
                                                   "wall_seconds": 1.0, "solve_threshold": 475.0}))
    report = write_report([path], tmp_path / "report").read_text()
    played = play(path, "solved", 1)
    caption = (f"ddqn, seed 4 (solved at 500 env steps): greedy episode of reset seed {played.seeds[0]}, "
               f"return {played.episodes[0].ret:.1f}, {played.episodes[0].outcome}, {played.episodes[0].length} steps")
    assert f"![solved ddqn](solved_ddqn.png)\n\n{caption}; the whole episode: [solved_ddqn.gif](solved_ddqn.gif)" in report
    strip = imageio.imread(tmp_path / "report" / "solved_ddqn.png")
    assert strip.shape[1] > 4 * strip.shape[0]
    assert len(imageio.mimread(tmp_path / "report" / "solved_ddqn.gif")) >= 1

    (path / "checkpoints" / "solved.ckpt").unlink()
    assert "ddqn: no run kept solving weights (checkpoints/solved.ckpt)." in write_report([path], tmp_path / "again").read_text()
