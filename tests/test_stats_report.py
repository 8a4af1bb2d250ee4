"""``udwer report``'s statistics and its greedy-return-by-expert-steps figure, on a small study whose run
directories are written as real runs write them: ``episodes.jsonl`` and ``evals.jsonl`` by the learner's
``RunLog`` from the actors' messages, ``summary.json`` by the launcher's ``build_summary``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from matplotlib.figure import Figure

from deploy import stats
from deploy.cli import main
from deploy.comparison import STATISTICS_JSON, STATISTICS_MD, Value, eval_curve, order_known, value_at, write_statistics
from deploy.headline import FIGURE, plot_method
from deploy.report import Run, by_algo, find_runs, window_lines, window_successes, write_report
from deploy.summary import build_summary
from learner.run_log import RunLog
from protocol.bus import WallClock
from protocol.config import load_config
from protocol.messages import EpisodeSummary, EvalResult

BUDGET, EPISODE, EVERY = 20_000, 500, 2_500


def write_run(study, algo, seed, flown_per_episode, solved_at, final_return, final_landed, status_ok=True,
              env="LunarLander-v3"):
    """40 training episodes of 500 steps, each logged as the learner received it (``learner_env_steps``
    500, 1000, ...), with ``flown_per_episode`` expert steps in 5 handovers; a 10-episode screen every
    2,500 env steps returning 10 × its index (100 at 25,000); at ``solved_at`` a full 100-episode
    evaluation of 210 (solving); the final evaluation at the budget, of the last weights (``eval.deliver =
    "final"``). The run log is handed no weights, so
    it keeps no ``solved.ckpt`` and the report plays no agent of these runs."""
    run_dir = study / f"{algo}-{env}-s{seed}"
    run_dir.mkdir(parents=True)
    cfg = load_config(None, [f"run.steps={BUDGET}", f'run.algo="{algo}"', f"run.seed={seed}", f'run.env_id="{env}"',
                             'eval.deliver="final"'])
    books = RunLog(cfg, run_dir, [0], WallClock())
    for i in range(BUDGET // EPISODE):
        books.episode(EpisodeSummary(actor_id=0, seq=i, episode=i, ret=0.0, length=EPISODE,
                                     expert_steps=flown_per_episode, handovers=5 if flown_per_episode else 0,
                                     watched=flown_per_episode, gaps=np.full(4 if flown_per_episode else 0, 3, np.int32),
                                     person_gaps=np.zeros(0, np.int32),
                                     outcome="success", env_steps=EPISODE * (i + 1), policy_version=i),
                      EPISODE * (i + 1))
    books.sync()
    version = 0
    for steps in range(EVERY, BUDGET + 1, EVERY):
        version += 1
        books.evaluation(EvalResult(weight_version=version, env_steps=steps, returns=np.full(10, steps / 250, np.float32),
                                    outcomes={"success": 10.0}, final=False))
        if steps == solved_at:
            books.evaluation(EvalResult(weight_version=version, env_steps=steps, returns=np.full(100, 210, np.float32),
                                        outcomes={"success": 100.0}, final=False))
    books.evaluation(EvalResult(weight_version=version, env_steps=BUDGET,
                                returns=np.full(100, final_return, np.float32),
                                outcomes={"success": float(final_landed), "failure": float(100 - final_landed)},
                                final=True))
    flown = flown_per_episode * BUDGET // EPISODE
    learner = {**books.stats(version), "env_steps": BUDGET, "expert_steps": flown, "handovers": 5 * BUDGET // EPISODE
               if flown else 0}
    books.close()
    (run_dir / "learner_stats.json").write_text(json.dumps(learner))
    summary = build_summary(run_dir, cfg, [], {}, 0, 1.0, None, not status_ok,
                            [{"started": 0.0, "wall_seconds": 1.0, "status": "ok", "processes": []}])
    (run_dir / "summary.json").write_text(json.dumps(summary))
    return run_dir


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """udwer flies 50 steps an episode, uniform 100, ddqn none; four seeds each."""
    out = tmp_path_factory.mktemp("study")
    for seed, (solve, ret, landed) in enumerate([(5000, 250, 95), (7500, 240, 92), (10000, 230, 90), (None, 150, 60)]):
        write_run(out, "udwer", seed, 50, solve, ret, landed)
    for seed, (solve, ret, landed) in enumerate([(10000, 220, 90), (12500, 215, 88), (None, 150, 70), (None, 100, 40)]):
        write_run(out, "uniform", seed, 100, solve, ret, landed)
    for seed, ret in enumerate([-100, -50, 0, 20]):
        write_run(out, "ddqn", seed, 0, None, ret, 0)
    write_report([out], out)
    return out


def metric(study, key):
    result = json.loads((study / STATISTICS_JSON).read_text())
    (env,) = result["envs"]
    assert env["env_id"] == "LunarLander-v3"
    found = next(m for m in env["metrics"] if m["key"] == key)
    return {m["algo"]: m for m in found["methods"]}, {(p["a"], p["b"]): p for p in found["pairs"]}


def test_steps_to_solve_count_an_unsolved_run_at_its_budget_and_say_when_the_iqm_is_a_lower_bound(study):
    methods, pairs = metric(study, "env_steps_to_solve")
    assert methods["udwer"]["values"] == [5000, 7500, 10000, 20000]
    assert methods["udwer"]["censored"] == [False, False, False, True]
    assert methods["udwer"]["iqm"] == 8750                 # 4 runs: the best and the worst cut, the unsolved one with it
    assert not methods["udwer"]["iqm_is_lower_bound"]
    assert methods["uniform"]["iqm"] == 16250 and methods["uniform"]["iqm_is_lower_bound"]   # (12,500 + ≥20,000) / 2
    assert methods["ddqn"]["iqm"] == 20000 and methods["ddqn"]["iqm_is_lower_bound"]
    for m in methods.values():
        assert m["ci"] == list(stats.bootstrap_ci(m["values"]))
        assert m["ci"][0] <= m["iqm"] <= m["ci"][1]
    assert methods["udwer"]["ci"] != [8750, 8750]
    udwer_uniform = pairs[("udwer", "uniform")]
    assert (udwer_uniform["n"], udwer_uniform["a_better"], udwer_uniform["ties"], udwer_uniform["b_better"]) == (4, 3, 1, 0)
    assert udwer_uniform["wilcoxon_p"] == pytest.approx(0.25)       # the tied seed dropped: 3 all one way
    assert pairs[("uniform", "ddqn")]["wilcoxon_p"] == pytest.approx(0.5)
    # Holm over the three pairs, p = 0.25, 0.25, 0.5: 0.25 × 3, then max(0.75, 0.25 × 2), then max(0.75, 0.5).
    assert [p["holm_p"] for p in pairs.values()] == pytest.approx([0.75, 0.75, 0.75])
    assert not any(p["significant"] for p in pairs.values())


def test_expert_steps_flown_to_solve_are_those_of_the_episodes_received_by_the_solve(study):
    methods, pairs = metric(study, "flown_to_solve")
    assert methods["udwer"]["values"] == [500, 750, 1000, 2000]     # 10, 15, 20 episodes × 50; unsolved: the run's
    assert methods["udwer"]["iqm"] == 875
    assert methods["uniform"]["values"] == [2000, 2500, 4000, 4000] and methods["uniform"]["iqm"] == 3250
    assert methods["ddqn"]["values"] == [0, 0, 0, 0] and methods["ddqn"]["censored"] == [False] * 4
    pair = pairs[("udwer", "uniform")]
    # Seed 2: 1,000 against ≥ 4,000, udwer's for sure; seed 3: ≥ 2,000 against ≥ 4,000, either might have won.
    assert (pair["a_better"], pair["ties"], pair["b_better"]) == (3, 1, 0)
    assert pair["wilcoxon_p"] == pytest.approx(2 / 8) and pair["smallest_p"] == pytest.approx(2 / 8)
    assert pair["median_difference"] == -1625.0                  # −1,500, −1,750, −3,000 and the tie's 0


@pytest.mark.parametrize("a, b, known", [
    (Value(5000), Value(20000, censored=True), True),            # solved before the other's whole run
    (Value(20000, censored=True), Value(20000, censored=True), False),
    (Value(1000, censored=True), Value(1500), False),            # unsolved at 1,000: it might have needed more
    (Value(2000, censored=True), Value(1500), True),             # already flew more than the other needed
    (Value(1500), Value(1500), True),
])
def test_a_pairs_order_is_known_unless_a_censored_bound_leaves_it_open(a, b, known):
    assert order_known(a, b, higher_is_better=False) is known
    assert order_known(b, a, higher_is_better=False) is known


def test_final_return_and_landings_come_from_the_final_evaluation(study):
    returns, pairs = metric(study, "final_return")
    assert {a: m["iqm"] for a, m in returns.items()} == {"udwer": 235.0, "uniform": 182.5, "ddqn": -25.0}
    assert pairs[("udwer", "ddqn")]["median_difference"] == 260.0
    assert pairs[("udwer", "ddqn")]["ttest_p"] < 0.05 and pairs[("udwer", "ddqn")]["holm_p"] == pytest.approx(0.375)
    landings, _ = metric(study, "final_successes")
    assert landings["udwer"]["values"] == [95, 92, 90, 60] and landings["udwer"]["iqm"] == 91.0


def test_the_greedy_return_within_each_budget_flown_is_the_last_evaluation_by_then(study):
    within_500, _ = metric(study, "return_within_500_flown")
    # udwer flies 50 steps an episode: 500 by 5,000 env steps, where seed 0's solving evaluation (210)
    # comes after the screen (20); uniform, 100 an episode, reaches 500 flown at 2,500 env steps (10).
    assert within_500["udwer"]["values"] == [210, 20, 20, 20] and within_500["uniform"]["values"] == [10] * 4
    assert within_500["ddqn"]["values"] == [-100, -50, 0, 20]       # flies nothing: all its evaluations count
    within_2500, pairs = metric(study, "return_within_2500_flown")
    assert within_2500["udwer"]["values"] == [250, 240, 230, 150]   # it never flew more than 2,000: its final
    assert within_2500["uniform"]["values"] == [50, 210, 50, 50]    # 2,500 flown at 12,500: seed 1's solve
    assert pairs[("udwer", "uniform")]["a_better"] == 4


def test_the_report_tables_show_iqm_interval_per_seed_and_every_pairs_p_values(study):
    report = (study / "report.md").read_text()
    section = report.split("## Statistics across seeds", 1)[1]
    assert (study / STATISTICS_MD).read_text().startswith("## Statistics across seeds")
    steps = section.split("#### env steps to solve (lower is better)", 1)[1].split("####", 1)[0]
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.strip().strip("|").split("|")]
            for line in steps.splitlines() if line.startswith("| ") and "---" not in line}
    lo, hi = stats.bootstrap_ci([5000, 7500, 10000, 20000])
    assert rows["udwer"] == ["udwer", "4", f"8,750 [{lo:,.0f}, {hi:,.0f}]", "8,750",
                             "s0 5,000, s1 7,500, s2 10,000, s3 ≥20,000"]
    assert rows["uniform"][2].startswith("≥16,250 [")
    assert rows["udwer − uniform"] == ["udwer − uniform", "4", "3 / 1 / 0", "−5,000", "0.25 (0.25)", "0.75", "0.0917",
                                       "not significant"]
    assert "| method | runs | IQM [95 % CI] | median | per seed (≥: not solved, a lower bound) |" in steps
    assert "| method | runs | IQM [95 % CI] | median | per seed |" in section.split("#### final greedy return", 1)[1]
    assert "below 6 seeds it cannot reach 0.05" in section
    assert "![return_by_flown](return_by_flown.png)" in report


def test_six_seeds_all_one_way_are_significant_and_fewer_never_are(tmp_path):
    for seed in range(6):
        write_run(tmp_path, "udwer", seed, 50, 5000, 250 + seed, 95)
        write_run(tmp_path, "uniform", seed, 100, 10000, 200 + 2 * seed, 90)
    write_statistics(by_algo(find_runs([tmp_path])), tmp_path)
    within_500, _ = metric(tmp_path, "return_within_500_flown")
    assert within_500["udwer"]["values"] == [210] * 6 and within_500["uniform"]["values"] == [10] * 6
    _, pairs = metric(tmp_path, "final_return")
    pair = pairs[("udwer", "uniform")]
    assert pair["wilcoxon_p"] == pytest.approx(1 / 32) and pair["holm_p"] == pytest.approx(1 / 32)
    assert pair["significant"]
    section = (tmp_path / STATISTICS_MD).read_text()
    row = next(line for line in section.split("#### final greedy return", 1)[1].splitlines()
               if line.startswith("| udwer − uniform"))
    assert row.endswith("| **udwer better** |")
    assert "| udwer − uniform | 6 | 6 / 0 / 0 | −5,000 | 0.0312 (0.0312) | 0.0312 | - | **udwer better** |" in section


def test_an_unfinished_run_is_left_out_of_the_statistics_and_named(tmp_path):
    write_run(tmp_path, "udwer", 0, 200, 5000, 250, 95)
    write_run(tmp_path, "udwer", 1, 200, 7500, 240, 90, status_ok=False)
    write_statistics(by_algo(find_runs([tmp_path])), tmp_path)
    methods, _ = metric(tmp_path, "env_steps_to_solve")
    assert methods["udwer"]["seeds"] == [0]
    section = (tmp_path / STATISTICS_MD).read_text()
    assert "Left out, not finished: udwer-LunarLander-v3-s1." in section
    # 200 steps flown an episode: 1,000 by the first screen, so nothing within 500.
    assert section.split("#### greedy return within 500", 1)[1].split("####", 1)[0].endswith("\n\nNo run has a value.\n\n")


def test_runs_of_different_envs_are_never_pooled(tmp_path):
    for seed in range(2):
        write_run(tmp_path, "ddqn", seed, 0, None, 100 + seed, 0, env="CartPole-v1")
        write_run(tmp_path, "ddqn", seed, 0, None, -100 - seed, 0)
    write_report([tmp_path], tmp_path)
    envs = json.loads((tmp_path / STATISTICS_JSON).read_text())["envs"]
    finals = {e["env_id"]: next(m for m in e["metrics"] if m["key"] == "final_return")["methods"][0]["values"]
              for e in envs}
    assert finals == {"CartPole-v1": [100, 101], "LunarLander-v3": [-100, -101]}
    assert "### CartPole-v1" in (tmp_path / STATISTICS_MD).read_text()
    assert {p.name for p in tmp_path.glob("return_by_flown*.png")} == {"return_by_flown_CartPole-v1.png",
                                                                      "return_by_flown_LunarLander-v3.png"}


def test_a_seeds_curve_is_its_last_evaluation_within_each_number_of_steps_flown(study):
    (run,) = find_runs([study / "udwer-LunarLander-v3-s0"])
    flown, returns = eval_curve(run)
    # Screens every 2,500 env steps (flown: 5 episodes × 50 each), the solving evaluation at 5,000, the final.
    assert flown.tolist() == [250, 500, 500, 750, 1000, 1250, 1500, 1750, 2000, 2000]
    assert returns.tolist() == [10, 20, 210, 30, 40, 50, 60, 70, 80, 250]
    assert np.array_equal(value_at((flown, returns), np.array([0, 250, 499, 500, 1999, 2000, 5000])),
                          [np.nan, 10, 10, 210, 70, 250, 250], equal_nan=True)


def test_the_figure_draws_each_methods_iqm_across_seeds_by_steps_flown(study):
    groups = by_algo(find_runs([study]))
    curves = [eval_curve(r) for r in groups["udwer"]]
    ax = Figure().subplots()
    plot_method(ax, "udwer", curves)
    x, y = ax.lines[0].get_xdata(), ax.lines[0].get_ydata()
    assert x[0] == 250 and x[-1] == 2000                       # from where every seed has an evaluation
    assert [value_at(c, np.array([1000.0]))[0] for c in curves] == [40, 40, 210, 40]   # seed 2 solved at 1,000 flown
    assert y.tolist() == pytest.approx([stats.iqm([value_at(c, np.array([at]))[0] for c in curves]) for at in x])
    assert y[-1] == 235.0                                       # the final evaluations: 250, 240, 230, 150
    assert ax.get_legend_handles_labels()[1] == ["udwer (n=4)"]
    assert (study / FIGURE).stat().st_size > 20_000


def test_udwer_report_prints_the_statistics_and_the_reports_path(study, tmp_path, capsys):
    assert main(["report", str(study), "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("## Statistics across seeds") and printed.rstrip().endswith(str(tmp_path / "report.md"))
    assert (tmp_path / FIGURE).exists() and (tmp_path / STATISTICS_JSON).exists()


def test_the_report_shows_each_long_runs_successes_per_250_training_episodes(tmp_path):
    """Where a long run declines: success % per window of 250 episodes, the last window shorter; a run of
    one window has no row."""
    long_run = Run(tmp_path, "udwer", 3, {}, [{"outcome": o} for o in
                                              ["success"] * 250 + ["success", "failure"] * 125 + ["timeout"] * 100])
    short_run = Run(tmp_path, "udwer", 4, {}, [{"outcome": "success"}] * 250)
    assert window_successes(long_run) == [100, 50, 0]
    lines = window_lines({"udwer": [long_run, short_run]})
    assert "| udwer | 3 | 100, 50, 0 |" in lines
    assert not any(line.startswith("| udwer | 4 |") for line in lines)
    assert window_lines({"udwer": [short_run]}) == []
