"""learner.run_log.RunLog: episodes and evaluations logged once each, read back after a restart, and the
weights that solved kept."""

from __future__ import annotations

import numpy as np
import pytest

from learner.durable import read_checkpoint
from learner.run_log import RunLog
from protocol.bus import WallClock
from protocol.config import load_config
from protocol.messages import EpisodeSummary, EvalResult

CFG = load_config(None, ["run.max_episodes=3"])


def summary(actor: int, seq: int, ret: float = 10.0) -> EpisodeSummary:
    return EpisodeSummary(actor_id=actor, seq=seq, episode=seq, ret=ret, length=100, expert_steps=5, handovers=2, watched=5,
                          gaps=np.array([7], np.int32),
                          person_gaps=np.zeros(0, np.int32), outcome="success", env_steps=100 * (seq + 1), policy_version=seq)


def evaluation(version: int, mean: float, episodes: int, final: bool = False) -> EvalResult:
    return EvalResult(weight_version=version, env_steps=1000 * version, returns=np.full(episodes, mean, np.float32),
                      outcomes={"success": float(episodes)}, final=final)


def test_each_episode_is_logged_once_and_a_restart_reads_them_back(tmp_path):
    books = RunLog(CFG, tmp_path, [0, 1], WallClock())
    assert not books.episode(summary(0, 0), 100)
    assert not books.episode(summary(0, 0), 150)
    assert not books.episode(summary(1, 0), 200)
    books.sync()
    assert books.acked() == {0: 1, 1: 1} and books.ledgers.duplicates == 1
    with pytest.raises(ValueError, match="unknown actor 7"):
        books.episode(summary(7, 0), 200)
    books.close()

    again = RunLog(CFG, tmp_path, [0, 1], WallClock())
    assert again.progress.episodes == 2 and again.acked() == {0: 1, 1: 1}
    assert not again.episode(summary(1, 0), 300)
    assert again.episode(summary(0, 1), 300), "the third episode uses up run.max_episodes = 3"
    assert again.stats(last_version=0)["episodes"] == 3 and again.stats(last_version=0)["outcomes"]["success"] == 3
    again.close()


def test_an_evaluation_is_logged_once_and_the_solving_weights_are_kept(tmp_path):
    books = RunLog(CFG, tmp_path, [0], WallClock())
    params = [np.full((8, 4), 0.5, np.float32), np.zeros(4, np.float32)]
    books.remember(3, params)
    assert books.evaluation(evaluation(3, 250.0, 10)) == (True, False), "a screen of 10 episodes cannot solve"
    assert books.evaluation(evaluation(3, 230.0, 100)) == (True, True)
    assert books.evaluation(evaluation(3, 230.0, 100)) == (False, False)
    saved = read_checkpoint(tmp_path / "checkpoints" / "solved.ckpt")
    np.testing.assert_array_equal(saved["params"][0], params[0])
    assert saved["eval"]["mean_return"] == 230.0
    stats = books.stats(last_version=0)
    assert stats["solved_at_env_steps"] == 3000 and stats["eval_results"] == {"logged": 2, "resends_dropped": 1}
    books.close()

    again = RunLog(CFG, tmp_path, [0], WallClock())
    assert again.stats(last_version=0)["solved_at_env_steps"] == 3000
    assert again.stats(last_version=0)["solved_checkpoint"].endswith("solved.ckpt")
    assert again.evaluation(evaluation(3, 250.0, 10)) == (False, False)
    assert again.evaluation(evaluation(5, 240.0, 100, final=True)) == (True, False)
    assert again.stats(last_version=0)["final_eval"]["mean_return"] == 240.0
    again.close()


def test_the_weights_the_final_evaluation_played_again_become_best_ckpt_and_a_restart_knows_them(tmp_path, caplog):
    books = RunLog(CFG, tmp_path, [0], WallClock())
    for version in range(3, 8):
        books.remember(version, [np.full((8, 4), version, np.float32), np.zeros(4, np.float32)])
    books.evaluation(evaluation(3, 150.0, 100))
    books.evaluation(evaluation(4, 250.0, 100))
    books.evaluation(evaluation(6, 300.0, 10))
    books.evaluation(evaluation(7, 120.0, 100))
    candidates = tmp_path / "checkpoints" / "candidates"
    assert sorted(p.name for p in candidates.iterdir()) == ["v3.ckpt", "v4.ckpt", "v7.ckpt"], "a screen is no candidate"
    assert books.stats(last_version=0)["best_eval"] is None and books.stats(last_version=0)["best_checkpoint"] is None
    books.close()

    again = RunLog(CFG, tmp_path, [0], WallClock())
    again.evaluation(evaluation(4, 231.0, 100, final=True))
    saved = read_checkpoint(tmp_path / "checkpoints" / "best.ckpt")
    assert saved["params"][0][0, 0] == 4.0 and saved["eval"]["mean_return"] == 250.0 and not candidates.exists()
    stats = again.stats(last_version=0)
    assert stats["best_eval"]["weight_version"] == 4 and stats["best_eval"]["mean_return"] == 250.0
    assert stats["final_eval"]["mean_return"] == 231.0 and stats["best_checkpoint"].endswith("best.ckpt")
    again.close()
    assert RunLog(CFG, tmp_path, [0], WallClock()).stats(last_version=0)["best_checkpoint"].endswith("best.ckpt")

    (tmp_path / "other").mkdir()
    elsewhere = RunLog(CFG, tmp_path / "other", [0], WallClock())
    with caplog.at_level("WARNING"):
        elsewhere.evaluation(evaluation(9, 100.0, 100, final=True))
    assert "the final evaluation played v9, whose weights no full evaluation kept: no best.ckpt" in caplog.text
    assert elsewhere.stats(last_version=0)["best_checkpoint"] is None and elsewhere.stats(last_version=0)["best_eval"] is None


def test_with_deliver_final_no_best_weights_are_kept(tmp_path):
    books = RunLog(load_config(None, ['eval.deliver="final"']), tmp_path, [0], WallClock())
    books.remember(3, [np.zeros((8, 4), np.float32), np.zeros(4, np.float32)])
    books.evaluation(evaluation(3, 150.0, 100))
    assert not (tmp_path / "checkpoints" / "best.ckpt").exists() and books.stats(last_version=0)["best_checkpoint"] is None
    books.close()


def test_the_final_evaluation_replaying_judged_weights_does_not_judge_them_again(tmp_path):
    books = RunLog(CFG, tmp_path, [0], WallClock())
    assert books.evaluation(evaluation(3, 150.0, 100)) == (True, False)
    assert books.evaluation(evaluation(3, 230.0, 100, final=True)) == (True, False), "a second draw of v3"
    assert books.stats(last_version=0)["solved_at_env_steps"] is None
    books.close()
    (tmp_path / "final").mkdir()
    final = RunLog(load_config(None, ["run.max_episodes=3", 'eval.deliver="final"']), tmp_path / "final", [0], WallClock())
    assert final.evaluation(evaluation(4, 230.0, 100, final=True)) == (True, True), "the final weights' only evaluation"
    final.close()


def test_a_learner_restarted_between_the_final_evaluation_and_best_ckpt_makes_it(tmp_path):
    books = RunLog(CFG, tmp_path, [0], WallClock())
    books.remember(3, [np.full((8, 4), 3.0, np.float32), np.zeros(4, np.float32)])
    books.evaluation(evaluation(3, 150.0, 100))
    books._promote = lambda version: None
    books.evaluation(evaluation(3, 140.0, 100, final=True))
    books.close()
    assert not (tmp_path / "checkpoints" / "best.ckpt").exists(), "the crash came before the promotion"
    again = RunLog(CFG, tmp_path, [0], WallClock())
    assert again.stats(last_version=0)["best_checkpoint"].endswith("best.ckpt")
    assert read_checkpoint(tmp_path / "checkpoints" / "best.ckpt")["params"][0][0, 0] == 3.0
    assert not (tmp_path / "checkpoints" / "candidates").exists()
    again.discard_candidates()
    again.close()
