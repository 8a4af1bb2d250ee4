"""``udwer study`` and ``udwer report`` on tiny budgets: real runs, figures, and Table 1 from the logs."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import time

import numpy as np
import pytest
from conftest import SMALL_RUN, reap_group, run_udwer, start_udwer
from matplotlib.figure import Figure

from deploy.report import by_algo, find_runs, outcome_counts, plot_band, report_markdown

pytestmark = pytest.mark.system


def table1_rows(report: str) -> dict[str, list[str]]:
    section = report.split("## Table 1", 1)[1].split("##", 1)[0]
    rows = [line.strip("|").split("|") for line in section.splitlines() if line.startswith("| ") and "---" not in line]
    return {cells[0].strip(): [c.strip() for c in cells] for cells in rows[1:]}


def test_study_runs_every_method_and_seed_then_reports(tmp_path):
    out = tmp_path / "study"
    args = ["study", "--algos", "udwer,ddqn", "--seeds", "0-1", "--steps", "1200", "--out", str(out),
            *SMALL_RUN]
    result, _, _ = run_udwer(args, out, timeout=900)
    assert result.returncode == 0, result.stdout
    runs = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert runs == ["ddqn-s0", "ddqn-s1", "udwer-s0", "udwer-s1"]
    for name in runs:
        summary = json.loads((out / name / "summary.json").read_text())
        assert summary["status"] == "ok" and summary["env_steps"] == 1200
        assert summary["config"]["run"]["stop_when_solved"] is False
    for figure in ("fig3_returns.png", "fig4_outcomes.png", "fig5_guidance.png"):
        assert (out / figure).stat().st_size > 10_000
    report = (out / "report.md").read_text()
    rows = table1_rows(report)
    assert set(rows) == {"udwer", "ddqn"}
    for algo, cells in rows.items():
        expected = {"success": 0, "timeout": 0, "failure": 0}
        seed_win_pct = []
        for name in sorted(n for n in runs if n.startswith(algo)):
            outcomes = [json.loads(line)["outcome"] for line in (out / name / "episodes.jsonl").read_text().splitlines()]
            for outcome in outcomes:
                expected[outcome] += 1
            seed_win_pct.append(100 * outcomes.count("success") / len(outcomes))
        runs_n, episodes, success, timeout, failure = (int(c) for c in cells[1:6])
        assert runs_n == 2
        assert (success, timeout, failure) == (expected["success"], expected["timeout"], expected["failure"])
        assert episodes == sum(expected.values()) > 0
        assert [float(w) for w in cells[9].split(", ")] == pytest.approx(seed_win_pct, abs=0.05)
    assert re.search(r"\| udwer \| .* \| \d+\.\d % \|", report)

    mtimes = {name: (out / name / "summary.json").stat().st_mtime for name in runs}
    again, _, _ = run_udwer(args, out, timeout=300)
    assert again.returncode == 0, again.stdout
    assert {name: (out / name / "summary.json").stat().st_mtime for name in runs} == mtimes


def test_table1_counts_the_first_episodes_and_names_unfinished_runs(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    episodes = [{"outcome": o, "ret": 0.0, "expert_steps": 0, "length": 10, "learner_env_steps": 10 * i}
                for i, o in enumerate(["win", "lose", "overtime", "win", "win"])]
    (run / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    (run / "summary.json").write_text(json.dumps({"status": "interrupted", "config": {"run": {"algo": "udwer", "seed": 0}},
                                                   "solved_at_env_steps": None, "final_eval": None,
                                                   "expert_share": 0.0, "wall_seconds": 1.0}))
    (found,) = find_runs([tmp_path])
    assert outcome_counts(found, limit=3) == {"success": 1, "failure": 1, "terminated": 0, "timeout": 1}
    assert outcome_counts(found) == {"success": 3, "failure": 1, "terminated": 0, "timeout": 1}
    assert "Not finished, counted up to where they stopped: run (interrupted)." in report_markdown(by_algo([found]), [], [])


def test_an_interrupted_study_stops_instead_of_starting_the_next_run(tmp_path):
    import signal

    from conftest import leftover_children, reap_group, start_udwer, wait_for_env_steps

    out = tmp_path / "study"
    proc = start_udwer(["study", "--algos", "udwer,ddqn", "--seeds", "0", "--steps", "1000000", "--out", str(out),
                        *SMALL_RUN])
    try:
        wait_for_env_steps(out / "udwer-s0", 300)
        proc.send_signal(signal.SIGINT)
        out_text, _ = proc.communicate(timeout=120)
        assert proc.returncode == 130, out_text
        assert json.loads((out / "udwer-s0" / "summary.json").read_text())["status"] == "interrupted"
        assert not (out / "ddqn-s0").exists()
        assert leftover_children(out / "udwer-s0") == []
    finally:
        reap_group(proc)


def test_a_rate_band_stays_between_0_and_100_percent():
    ax = Figure().subplots()
    plot_band(ax, [np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 1.0])], "two seeds", scale=100, rate=True)
    band = ax.collections[0].get_paths()[0].vertices[:, 1]
    assert band.min() == 0.0 and band.max() == 100.0


def test_a_study_on_the_memory_bus_runs_its_pairs_in_parallel_and_repeats(tmp_path):
    """Each (method, seed) a worker process on the in-memory bus; a second study of the same pairs logs the
    same evaluations and episodes, byte for byte."""
    logged = []
    for name in ("first", "second"):
        out = tmp_path / name
        args = ["study", "--bus", "memory", "--algos", "udwer,ddqn", "--seeds", "0", "--steps", "1200",
                "--out", str(out), *SMALL_RUN]
        result, _, _ = run_udwer(args, out, timeout=900)
        assert result.returncode == 0, result.stdout
        for algo in ("udwer", "ddqn"):
            summary = json.loads((out / f"{algo}-s0" / "summary.json").read_text())
            assert summary["status"] == "ok" and summary["bus"] == "memory" and summary["env_steps"] == 1200
            assert (out / f"{algo}-s0" / "logs" / "run.log").stat().st_size > 0
        assert (out / "report.md").exists()
        logged.append({algo: [(out / f"{algo}-s0" / f).read_bytes() for f in ("evals.jsonl", "episodes.jsonl")]
                       for algo in ("udwer", "ddqn")})
    assert logged[0] == logged[1]


def test_a_memory_study_run_that_fails_is_named_and_the_others_still_finish_and_are_reported(tmp_path):
    """phil cannot run on CartPole (its danger test knows LunarLander only): that run raises in its worker,
    the ddqn run beside it finishes, the report covers it, and the study exits 1 naming the failed run."""
    out = tmp_path / "study"
    args = ["study", "--bus", "memory", "--algos", "phil,ddqn", "--seeds", "0", "--steps", "600", "--out", str(out),
            "--set", 'run.env_id="CartPole-v1"', "--set", 'run.algo="ddqn"', *SMALL_RUN]
    result, _, leftover = run_udwer(args, out, timeout=600)
    assert result.returncode == 1, result.stdout
    assert "phil-s0 failed; the study goes on without it" in result.stdout
    assert "udwer study: 1 run(s) failed (phil-s0" in result.stdout
    summary = json.loads((out / "ddqn-s0" / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["env_steps"] == 600
    assert (out / "report.md").exists() and leftover == []



def test_a_stop_sent_to_a_memory_study_alone_ends_its_running_runs_as_interrupted(tmp_path):
    """SIGINT to the study's process only (not its group, as a supervisor or ``kill`` sends it), once its
    first run has delivered an evaluation (the memory bus's metrics follow virtual time, which hardly
    moves): the runs in the workers end as interrupted too, instead of playing out their million steps.
    Six runs are more than the workers and their queue hold, so some are queued, none lost."""
    out = tmp_path / "study"
    proc = start_udwer(["study", "--bus", "memory", "--algos", "udwer,ddqn", "--seeds", "0-2", "--steps", "1000000",
                        "--out", str(out), *SMALL_RUN])
    try:
        log = out / "udwer-s0" / "logs" / "run.log"
        deadline = time.monotonic() + 300
        while not (log.exists() and "acknowledged" in log.read_text()) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert log.exists() and "acknowledged" in log.read_text(), "udwer-s0 never delivered an evaluation"
        proc.send_signal(signal.SIGINT)
        try:
            out_text, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            raise AssertionError("the study was still running 60 s after its SIGINT") from None
        assert proc.returncode == 130, out_text
        started = [f"{algo}-s{seed}" for seed in range(3) for algo in ("udwer", "ddqn")
                   if (out / f"{algo}-s{seed}").exists()]
        assert "udwer-s0" in started
        for run in started:
            assert json.loads((out / run / "summary.json").read_text())["status"] == "interrupted", run
    finally:
        reap_group(proc)
