"""``benchmarks/budgets.py`` on levers files: each file one method at one budget, the statistics those of
``udwer report``, and files that cannot make one table refused."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deploy import stats

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import budgets  # noqa: E402


def levers_file(path: Path, overrides: list[str], finals: list[float]) -> Path:
    lines = [{"name": path.stem, "seed": seed, "overrides": overrides,
              "final": {"mean": mean, "std": 50.0, "landed": 80 + seed},
              "last": {"mean": mean - 10, "std": 50.0, "landed": 70}} for seed, mean in enumerate(finals)]
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    return path


def test_levers_files_make_each_budgets_table_with_the_reports_statistics(tmp_path):
    ours = [200.0, 230.0, 250.0, 190.0, 240.0]
    theirs = [210.0, 220.0, 240.0, 180.0, 230.0]
    files = [levers_file(tmp_path / "u500.jsonl", ["control.expert_budget=500"], ours),
             levers_file(tmp_path / "t500.jsonl", ["control.expert_budget=1000", "control.expert_budget=500",
                                                   'run.algo="thrifty"'], theirs),
             levers_file(tmp_path / "bc1000.jsonl", ['run.algo="bc"', "bc.steps=1000"], theirs)]
    by_budget = budgets.load(files)
    assert list(by_budget) == [500, 1000]
    returns = budgets.metric(by_budget[500], "final_return")
    udwer = next(m for m in returns["methods"] if m["algo"] == "udwer")
    assert udwer["iqm"] == pytest.approx(stats.iqm(np.array(ours)))
    pair = returns["pairs"][0]
    assert {pair["a"], pair["b"]} == {"udwer", "thrifty"} and pair["n"] == 5
    landed = budgets.metric(by_budget[500], "final_successes")
    assert next(m for m in landed["methods"] if m["algo"] == "udwer")["values"] == [80.0, 81.0, 82.0, 83.0, 84.0]
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "budgets.py"), *map(str, files),
                          "--plot", str(tmp_path / "plot.png")], capture_output=True, text=True, check=True).stdout
    assert "| 500 | thrifty | 5 |" in out and "| 1,000 | bc | 5 |" in out
    assert (tmp_path / "plot.png").stat().st_size > 0


def test_two_files_of_one_method_and_budget_a_file_of_mixed_seeds_or_files_of_two_envs_are_refused(tmp_path):
    one = levers_file(tmp_path / "a.jsonl", [], [200.0])
    two = levers_file(tmp_path / "b.jsonl", ["control.expert_budget=1000"], [210.0])
    with pytest.raises(SystemExit, match="a second file of udwer at budget 1,000"):
        budgets.load([one, two])
    mixed = tmp_path / "mixed.jsonl"
    mixed.write_text(one.read_text() + levers_file(tmp_path / "c.jsonl", ["control.expert_budget=500"],
                                                   [1.0]).read_text())
    with pytest.raises(SystemExit, match="not one"):
        budgets.load([mixed])
    cartpole = levers_file(tmp_path / "d.jsonl", ['run.env_id="CartPole-v1"', 'run.algo="ddqn"'], [100.0])
    with pytest.raises(SystemExit, match="one table is of one env"):
        budgets.load([one, cartpole])
