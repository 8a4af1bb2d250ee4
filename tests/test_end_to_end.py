"""``udwer run`` as a subprocess: whole runs of every process over a real Zenoh router on loopback."""

from __future__ import annotations

import json
import re
import signal

import numpy as np
import pytest
from conftest import SMALL_RUN, leftover_children, reap_group, run_udwer, start_udwer, wait_for_env_steps

from deploy.launcher import free_endpoint
from expert_service.dataset import load_dataset
from learner.guidance_data import read_guidance
from protocol.messages import SOURCES

pytestmark = pytest.mark.system


def test_two_actor_run_loses_nothing_and_uses_new_weights(tmp_path, endpoint, run_id):
    run_dir = tmp_path / "run"
    result, summary, leftover = run_udwer(
        ["run", "--actors", "2", "--steps", "3000", "--seed", "3", "--listen", endpoint, "--run-id", run_id,
         "--run-dir", str(run_dir), "--no-progress", *SMALL_RUN], run_dir, timeout=400)
    assert result.returncode == 0, result.stdout
    assert leftover == []
    assert summary["status"] == "ok"
    assert sorted(p["role"] for p in summary["processes"]) == ["actor", "actor", "evaluator", "expert", "learner", "router"]
    assert all(p["exit_code"] == 0 for p in summary["processes"]), summary["processes"]
    t = summary["transitions"]
    assert t["lost"] == 0 and t["duplicated"] == 0
    assert t["stored"] == t["sent"] == summary["env_steps"] == 3000
    assert summary["expert_steps"] > 0
    assert summary["weight_version"] > 1
    assert summary["learner_updates"] > 0
    assert set(summary["actor_weight_versions"]) == {"0", "1"}
    assert all(v > 1 for v in summary["actor_weight_versions"].values())
    assert summary["protocol_errors"] == 0
    assert summary["final_eval"]["episodes"] == 3
    assert summary["config"]["run"]["seed"] == 3
    episodes = (run_dir / "episodes.jsonl").read_text().splitlines()
    assert len(episodes) == summary["episodes"] > 0
    assert sum(summary["outcomes"].values()) == summary["episodes"]
    answers = load_dataset(run_dir / "expert")
    assert len(answers) >= summary["expert_steps"]
    assert answers.obs.shape == (len(answers), 8)
    assert "transitions" in result.stdout and "lost 0" in result.stdout
    check_handovers(summary, answers, [json.loads(e) for e in episodes])
    assert "person's cost" in result.stdout and "robot-gated: flown + 1 s reaction per handover" in result.stdout


def check_handovers(summary: dict, answers, episodes: list[dict]) -> None:
    """The handovers the actors counted are the runs of consecutive steps the expert's own record says it
    took (each answer the actor waited past its timeout for may split or drop one), and the person's cost
    follows from them: robot-gated, 1 s (50 steps at LunarLander's 50 Hz) per handover."""
    took = {(a, e, s) for a, e, s, i in zip(answers.actor_id, answers.episode, answers.step, answers.intervene) if i}
    recount = sum((a, e, s - 1) not in took for a, e, s in took)
    assert abs(summary["handovers"] - recount) <= summary["expert_timeouts"]
    assert 0 < sum(e["handovers"] for e in episodes) <= summary["handovers"] <= summary["expert_steps"]
    run = summary["human_cost"]["run"]
    assert (run["flown"], run["handovers"]) == (summary["expert_steps"], summary["handovers"])
    assert run["attended"] == min(summary["expert_steps"] + 50 * summary["handovers"], summary["env_steps"])


def run_small(algo: str, steps: int, run_dir, endpoint: str, run_id: str, *extra: str) -> tuple[dict, object]:
    """A small ``udwer run`` that must exit 0 and leave no process behind; (summary, stdout)."""
    result, summary, leftover = run_udwer(
        ["run", "--algo", algo, "--steps", str(steps), "--listen", endpoint, "--run-id", run_id,
         "--run-dir", str(run_dir), "--no-progress", *SMALL_RUN, *extra], run_dir, timeout=300)
    assert result.returncode == 0, result.stdout
    assert leftover == []
    return summary, result.stdout


def test_ddqn_runs_without_an_expert(tmp_path, endpoint, run_id):
    summary, _ = run_small("ddqn", 1500, tmp_path / "run", endpoint, run_id)
    assert "expert" not in {p["role"] for p in summary["processes"]}
    assert summary["expert_steps"] == 0
    assert summary["transitions"]["stored"] == 1500


@pytest.mark.parametrize("env_id,threshold,max_length", [("CartPole-v1", 475.0, 500), ("Acrobot-v1", -100.0, 500)])
def test_other_envs_are_counted_by_their_own_rules(tmp_path, endpoint, run_id, env_id, threshold, max_length):
    """CartPole: a fallen pole is a failure, balancing to the limit a success; Acrobot: reaching the goal
    (terminated) is a success, the limit a timeout. "Solved" is judged against the env's own threshold."""
    run_dir = tmp_path / "run"
    summary, stdout = run_small("ddqn", 2000, run_dir, endpoint, run_id, "--env", env_id)
    assert summary["status"] == "ok" and summary["solve_threshold"] == threshold
    assert summary["transitions"]["stored"] == summary["env_steps"] == 2000
    episodes = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines()]
    assert len(episodes) == summary["episodes"] > 0
    for e in episodes:
        at_limit = e["length"] == max_length
        if env_id == "CartPole-v1":
            assert e["outcome"] == ("success" if at_limit else "failure"), e
        else:
            assert e["outcome"] == ("timeout" if at_limit else "success"), e
    counted = {k: sum(e["outcome"] == k for e in episodes) for k in summary["outcomes"]}
    assert counted == summary["outcomes"]
    if env_id == "CartPole-v1":
        assert summary["outcomes"]["failure"] > 0
    solved = summary["solved_at_env_steps"]
    assert solved is None or any(e["env_steps"] == solved and e["mean_return"] >= threshold for e in summary["evals"])
    assert f"threshold {threshold:g}" in stdout or summary["solved_at_env_steps"] is not None


def test_a_used_run_directory_is_refused_unless_overwritten(tmp_path, endpoint, run_id):
    run_dir = tmp_path / "run"
    (run_dir / "expert").mkdir(parents=True)
    (run_dir / "expert" / "0.msgpack").write_bytes(b"an hour of a person's guidance")
    result, _, _ = run_udwer(["run", "--run-dir", str(run_dir), "--listen", endpoint, "--no-progress"], run_dir, 60)
    assert result.returncode == 2 and "--overwrite" in result.stdout and "--resume" in result.stdout
    assert (run_dir / "expert" / "0.msgpack").read_bytes() == b"an hour of a person's guidance"
    summary, _ = run_small("ddqn", 600, run_dir, endpoint, run_id, "--overwrite")
    assert summary["status"] == "ok" and not (run_dir / "expert").exists()


def test_bad_config_value_is_named(tmp_path, endpoint):
    result, summary, _ = run_udwer(["run", "--set", "learner.lr=-1", "--listen", endpoint,
                                    "--run-dir", str(tmp_path / "run")], tmp_path / "run", timeout=60)
    assert result.returncode == 2
    assert "learner.lr" in result.stdout
    assert summary == {}


def test_sigint_stops_every_process(tmp_path, endpoint, run_id):
    run_dir = tmp_path / "run"
    proc = start_udwer(["run", "--steps", "1000000", "--listen", endpoint, "--run-id", run_id,
                        "--run-dir", str(run_dir), "--no-progress", *SMALL_RUN])
    try:
        wait_for_env_steps(run_dir, 300)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=120)
        assert proc.returncode == 130, out
        assert leftover_children(run_dir) == []
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["status"] == "interrupted"
        assert summary["env_steps"] > 300
    finally:
        reap_group(proc)


def test_phil_expert_watches_every_step_and_takes_over_sometimes(tmp_path, endpoint, run_id):
    run_dir = tmp_path / "run"
    summary, _ = run_small("phil", 1500, run_dir, endpoint, run_id)
    assert summary["transitions"]["stored"] == 1500 and summary["transitions"]["lost"] == 0
    answers = load_dataset(run_dir / "expert")
    assert len(answers) >= 1400
    assert 0 < summary["expert_steps"] <= int(answers.intervene.sum()) < len(answers)


def test_a_runs_expert_rows_become_a_guidance_dataset_that_a_new_run_preloads(tmp_path, endpoint, run_id):
    first, stdout = run_small("udwer", 1500, tmp_path / "first", endpoint, run_id)
    path = tmp_path / "first" / "guidance.msgpack"
    chunks = read_guidance([path])
    rows = sum(len(c) for c in chunks)
    expert_by_source = {k: v for k, v in first["steps_by_source"].items() if k != "agent"}
    assert rows == first["guidance"]["rows"] == sum(expert_by_source.values()) == first["expert_steps"] > 0
    codes = np.concatenate([c.source for c in chunks])
    assert {SOURCES[c]: int(n) for c, n in zip(*np.unique(codes, return_counts=True))} == expert_by_source
    assert f"{rows:,} rows in {path}" in stdout
    second, stdout = run_small("udwer", 1200, tmp_path / "second", free_endpoint(), run_id + "-2", "--guidance", str(path))
    assert second["preloaded_expert_rows"] == rows
    assert second["env_steps"] == second["transitions"]["stored"] == 1200    # preloaded rows are not env steps
    assert sum(second["steps_by_source"].values()) == 1200
    assert re.search(rf"preloaded expert rows\s+{rows:,}\n", stdout)


def test_one_process_of_three_envs_is_three_logical_actors_and_loses_nothing(tmp_path, endpoint, run_id):
    from test_faults import assert_each_finished_episode_logged_once

    run_dir = tmp_path / "run"
    summary, stdout = run_small("udwer", 3000, run_dir, endpoint, run_id, "--actors", "1", "--envs", "3")
    assert summary["status"] == "ok"
    assert [p["id"] for p in summary["processes"] if p["role"] == "actor"] == ["0"]
    assert summary["logical_actors"] == 3 and summary["actor_processes"] == 1
    assert set(summary["actor_weight_versions"]) == {"0", "1", "2"}
    assert all(v > 1 for v in summary["actor_weight_versions"].values())
    t = summary["transitions"]
    assert t["stored"] == t["sent"] == summary["env_steps"] == summary["actor_env_steps"] == 3000
    assert t["lost"] == 0 and t["duplicated"] == 0 and t["gaps"] == 0
    assert summary["protocol_errors"] == 0
    assert_each_finished_episode_logged_once(run_dir, summary)
    episodes = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines()]
    assert {e["actor_id"] for e in episodes} == {0, 1, 2}
    assert "3 logical in 1 process(es) of 3 env(s)" in stdout
