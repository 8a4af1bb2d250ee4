"""learner.board.RunBoard: what the learner hands it lands in TensorBoard event files, one TensorBoard run per
part of the run, read back with TensorBoard's own reader."""

from __future__ import annotations

import numpy as np
import pytest
from board_events import read_board, values

from learner.board import RunBoard, expert_tag
from learner.run_log import RunLog
from protocol.bus import WallClock
from protocol.config import load_config
from protocol.messages import TRANSITION_COLUMNS, EpisodeSummary, EvalResult, Metrics, TransitionChunk


def chunk(actor: int, b: list[float], source: list[int]) -> TransitionChunk:
    n = len(b)
    columns = {name: np.zeros((n, 8) if spec.ndim == 2 else n, spec.dtype) for name, spec in TRANSITION_COLUMNS.items()}
    columns.update(b=np.array(b, np.float32), source=np.array(source, np.int8))
    return TransitionChunk(actor_id=actor, seq=0, **columns)


def episode(actor: int, seq: int, ret: float, outcome: str) -> EpisodeSummary:
    return EpisodeSummary(actor_id=actor, seq=seq, episode=seq, ret=ret, length=200, expert_steps=50, handovers=2, watched=50,
                          gaps=np.array([20], np.int32),
                          person_gaps=np.zeros(0, np.int32), outcome=outcome, env_steps=200 * (seq + 1), policy_version=1)


def test_each_part_is_a_tensorboard_run_with_its_scalars(tmp_path, caplog):
    board = RunBoard(tmp_path / "tb")
    board.role_metrics(Metrics(role="actor", id="1", values={"lambda": 0.5}))
    board.learner({"env_steps": 100, "loss": 0.5, "td_error": 0.7, "q_mean": 3.0, "replay_fill": 0.1,
                   "updates_per_s": 400.0, "weight_version": 2})
    board.chunk(chunk(1, [0.1, 0.3, 0.5, 0.3], [0, 2, 2, 0]))
    board.chunk(chunk(1, [0.2, 0.4], [0, 0]))
    board.role_metrics(Metrics(role="actor", id="1", values={"lambda": 0.25, "env_steps": 52.0}))
    board.role_metrics(Metrics(role="actor", id="1", values={"lambda": float("inf")}))
    board.role_metrics(Metrics(role="expert", id="0", values={
        "answers": 9.0, "human_answers": 7.0, "takeovers": 2.0, "fallback_agent": 1.0, "ended_lease": 1.0,
        "wait_p50_ms": 120.0, "key_to_env_p99_ms": 30.0, "wait_n": 4.0}))
    board.role_metrics(Metrics(role="expert", id="../../x", values={"answers": 1.0}))
    board.role_metrics(Metrics(role="expert", id="../../x", values={"answers": 1.0}))
    assert [r.getMessage() for r in caplog.records] == ["tensorboard: expert metrics with id '../../x' dropped (not a name)"]
    board.role_metrics(Metrics(role="learner", id="0", values={"loss": 9.0}))
    board.learner({"env_steps": 200, "loss": 0.25, "td_error": 0.5, "q_mean": 4.0, "replay_fill": 0.2,
                   "updates_per_s": 410.0, "weight_version": 3})
    board.close()

    parts = read_board(tmp_path / "tb")
    assert sorted(parts) == [".", "actor-1", "expert-0"]
    learner = parts["."]
    assert learner["learner/loss"] == [(100, 0.5), (200, 0.25)]
    assert values(learner["learner/weight_version"]) == [2, 3]
    for tag in ("td_error", "q_mean", "replay_fill", "updates_per_s"):
        assert len(learner[f"learner/{tag}"]) == 2
    actor = parts["actor-1"]
    # the steps stored in an interval of the learner's metrics, written with its next record
    assert actor["actor/b_mean"] == [(200, pytest.approx(0.3))] and actor["actor/b_max"] == [(200, 0.5)]
    assert actor["actor/expert_share"] == [(200, pytest.approx(1 / 3))]
    # none before the learner's first record (no step to put it at); an infinite λ (no expert asked) left out
    assert actor["actor/lambda"] == [(100, 0.25)]
    assert sorted(parts["expert-0"]) == ["control_ended/lease", "expert/answers", "fallbacks/agent",
                                         "latency/key_to_env_p99_ms", "latency/wait_n", "latency/wait_p50_ms",
                                         "operator/human_answers", "operator/takeovers"]
    assert parts["expert-0"]["latency/wait_p50_ms"] == [(100, 120.0)]


def test_expert_tags_group_an_operators_metrics():
    assert expert_tag("interventions") == "expert/interventions"
    assert expert_tag("heartbeat_gap_p99_ms") == "latency/heartbeat_gap_p99_ms"
    assert expert_tag("fallback_heuristic") == "fallbacks/heuristic"
    assert expert_tag("page_refused") == "operator/page_refused"


def test_the_run_log_writes_each_episode_and_evaluation_once(tmp_path):
    cfg = load_config(None, ["eval.episodes=4", "eval.screen_episodes=0"])
    board = RunBoard(tmp_path / "tb")
    books = RunLog(cfg, tmp_path, [0], WallClock(), board)
    books.episode(episode(0, 0, -120.0, "failure"), 300)
    books.episode(episode(0, 0, -120.0, "failure"), 350)
    books.episode(episode(0, 1, 230.0, "success"), 500)
    books.remember(5, [np.zeros((8, 4), np.float32), np.zeros(4, np.float32)])
    returns = np.array([210.0, 250.0, 190.0, 230.0], np.float32)
    books.evaluation(EvalResult(weight_version=5, env_steps=480, returns=returns, outcomes={"success": 4.0}, final=False))
    books.evaluation(EvalResult(weight_version=5, env_steps=480, returns=returns, outcomes={"success": 4.0}, final=False))
    books.close()
    board.close()

    parts = read_board(tmp_path / "tb")
    actor = parts["actor-0"]
    assert actor["episode/return"] == [(300, -120.0), (500, 230.0)]
    assert values(actor["episode/failure"]) == [1.0, 0.0] and values(actor["episode/success"]) == [0.0, 1.0]
    assert values(actor["episode/length"]) == [200, 200] and values(actor["episode/expert_share"]) == [0.25, 0.25]
    assert values(actor["episode/handovers"]) == [2, 2]
    evaluator = parts["."]
    assert evaluator["eval/mean_return"] == [(480, 220.0)]
    assert evaluator["eval/success_rate"] == [(480, 1.0)]
    assert evaluator["eval/solved"] == [(480, 1.0)]
