"""The statistics of ``udwer report``: per metric, every method's IQM [95 % CI] across its seeds, then
every pair of methods compared on the seeds both ran (the definitions in ``deploy.stats``).

Only finished runs (``summary.json`` status ``ok``) count; the others are named. Runs of different envs
are never pooled: each env has its own tables. Two methods are paired seed by seed: the ``k``-th run of
seed ``s`` of one (in path order) with the ``k``-th run of seed ``s`` of the other, so that two studies of
the same seeds passed together pair within each study.

Unsolved runs are *censored*: their env steps (or expert steps flown) to solve are unknown but at least
what the run used, and count as that. A per-seed value shown as ``≥ v`` is such a lower bound, and an
IQM marked ``≥`` is one too (it would rise if those runs had gone on to solve later). In a pair, a seed
whose order is unknown (:func:`order_known`) counts as a tie; otherwise the paired tests see the censored
value, which keeps the sign of the difference but can understate its size.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from deploy import stats
from protocol.methods import METHODS
from protocol.records import read_json_lines

if TYPE_CHECKING:
    from deploy.report import Run

STATISTICS_JSON = "statistics.json"
STATISTICS_MD = "statistics.md"


@dataclasses.dataclass(frozen=True)
class Value:
    """One run's value of a metric."""

    value: float
    censored: bool = False
    """An unsolved run: the value is a lower bound of what solving would have taken."""


def uses_expert(run: Run) -> bool:
    known = METHODS.get(run.algo)
    return known.uses_expert if known else run.summary.get("expert_steps", 0) > 0


def env_of(run: Run) -> str:
    return run.summary["config"]["run"].get("env_id", "env not recorded")


def steps_to_solve(run: Run) -> Value:
    solved = run.summary.get("solved_at_env_steps")
    return Value(solved) if solved is not None else Value(run.summary["env_steps"], censored=True)


def flown_at(run: Run, env_steps: ArrayLike) -> np.ndarray:
    """Expert steps flown in the training episodes the learner had received by each of ``env_steps``."""
    received = np.array([e["learner_env_steps"] for e in run.episodes], dtype=np.int64)
    order = np.argsort(received, kind="stable")
    flown = np.concatenate([[0], np.cumsum(np.array([e["expert_steps"] for e in run.episodes], np.int64)[order])])
    return flown[np.searchsorted(received[order], np.asarray(env_steps), side="right")]


def flown_to_solve(run: Run) -> Value:
    """From ``summary.json``'s ``human_cost`` where the run counted it, else from its episode log; 0, never
    censored, for a method that asks no expert."""
    if not uses_expert(run):
        return Value(0)
    cost = run.summary.get("human_cost") or {}
    solved = run.summary.get("solved_at_env_steps")
    if solved is not None:
        return Value(cost["to_solve"]["flown"] if cost.get("to_solve") else int(flown_at(run, [solved])[0]))
    return Value(cost["run"]["flown"] if cost.get("run") else run.summary.get("expert_steps", 0), censored=True)


def eval_curve(run: Run) -> tuple[np.ndarray, np.ndarray] | None:
    """Each of the run's evaluations (screens and full ones, in env-step order) as the expert steps flown
    in the training episodes the learner had received by its env steps, and its mean greedy return. With
    ``eval.deliver = "best"`` the final evaluation replays earlier weights and is no point of the curve
    (the last weights' own evaluation ends it)."""
    replayed = run.summary.get("config", {}).get("eval", {}).get("deliver") == "best"
    evals = sorted((e for e in read_json_lines(run.path / "evals.jsonl")[0] if not (replayed and e.get("final"))),
                   key=lambda e: (e["env_steps"], e.get("final", False)))
    if not evals:
        return None
    return flown_at(run, [e["env_steps"] for e in evals]), np.array([e["mean_return"] for e in evals], np.float64)


def value_at(curve: tuple[np.ndarray, np.ndarray], grid: np.ndarray) -> np.ndarray:
    """The return of the last evaluation with at most ``grid[i]`` steps flown (NaN before the first): what
    the run's agent did for that many steps of a person's flying; past the run's last step flown, its last
    evaluation (the agent asked for no more)."""
    flown, returns = curve
    last = np.searchsorted(flown, grid, side="right") - 1
    return np.where(last >= 0, returns[np.maximum(last, 0)], np.nan)


FLOWN_BUDGETS = (500, 1_000, 2_500)
"""Expert steps flown at which the methods' greedy returns are compared (issue 20's budgets)."""


def return_within(budget: int) -> Callable[[Run], Value | None]:
    """The greedy return of a run's last evaluation within ``budget`` steps flown; None if it had none."""
    def measure(run: Run) -> Value | None:
        curve = eval_curve(run)
        value = np.nan if curve is None else float(value_at(curve, np.array([budget]))[0])
        return None if np.isnan(value) else Value(value)
    return measure


def final_return(run: Run) -> Value | None:
    final = run.summary.get("final_eval")
    return Value(final["mean_return"]) if final else None


def last_return(run: Run) -> Value | None:
    last = run.summary.get("last_eval")
    return Value(last["mean_return"]) if last else None


def final_successes(run: Run) -> Value | None:
    final = run.summary.get("final_eval")
    if not final or "outcomes" not in final:
        return None
    return Value(100.0 * final["outcomes"]["success"] / final["episodes"])


@dataclasses.dataclass(frozen=True)
class Metric:
    key: str
    title: str
    higher_is_better: bool
    measure: Callable[[Run], Value | None]
    """The run's value, None where the run has none (no final evaluation)."""
    digits: int
    """Decimals shown."""


METRICS = (
    Metric("env_steps_to_solve", "env steps to solve", False, steps_to_solve, 0),
    Metric("flown_to_solve", "expert steps flown to solve", False, flown_to_solve, 0),
    *(Metric(f"return_within_{n}_flown", f"greedy return within {n:,} expert steps flown (the last evaluation by "
             f"then; a run not evaluated by then has none)", True, return_within(n), 1) for n in FLOWN_BUDGETS),
    Metric("final_return", "final greedy return (mean over the final evaluation's episodes: the delivered weights, "
           "eval.deliver)", True, final_return, 1),
    Metric("last_return", "the last weights' greedy return (their full evaluation; with eval.deliver = 'final' "
           "the final one)", True, last_return, 1),
    Metric("final_successes", "final greedy successes (% of the final evaluation's episodes; LunarLander: landed)",
           True, final_successes, 1),
)


def pair_keys(runs: list[Run]) -> list[tuple[int, int]]:
    """(seed, occurrence of that seed in path order) for each of ``runs``, in their order."""
    seen: dict[int, int] = {}
    keys = {}
    for run in sorted(runs, key=lambda r: (r.seed, str(r.path))):
        keys[id(run)] = (run.seed, seen.get(run.seed, 0))
        seen[run.seed] = seen.get(run.seed, 0) + 1
    return [keys[id(r)] for r in runs]


def order_known(a: Value, b: Value, higher_is_better: bool) -> bool:
    """Whether it is known which of two runs did better: not if both are censored, nor if a censored
    one's bound is already at least as good as the other's value (solving could have taken either side)."""
    def worse(x: Value, y: Value) -> bool:
        return x.value < y.value if higher_is_better else x.value > y.value
    return not (a.censored and b.censored) and not (a.censored and not worse(a, b)) and \
        not (b.censored and not worse(b, a))


def is_lower_bound(values: np.ndarray, censored: np.ndarray, higher_is_better: bool) -> bool:
    """Whether the IQM depends on a censored value: it changes when those are made worse still."""
    if not censored.any():
        return False
    worse = values.copy()
    worse[censored] += (-1 if higher_is_better else 1) * (1.0 + 10 * np.abs(values).max())
    return not np.isclose(stats.iqm(worse), stats.iqm(values))


def metric_stats(metric: Metric, groups: dict[str, list[Run]]) -> dict:
    """One metric's IQM [95 % CI] per method and its paired comparisons, as plain data."""
    methods: list[dict] = []
    paired_values: dict[str, dict[tuple[int, int], Value]] = {}
    for algo, runs in groups.items():
        measured = [(r, v) for r in runs if (v := metric.measure(r)) is not None]
        if not measured:
            continue
        values = np.array([v.value for _, v in measured], dtype=np.float64)
        censored = np.array([v.censored for _, v in measured])
        lo, hi = stats.bootstrap_ci(values)
        methods.append({"algo": algo, "runs": [r.path.name for r, _ in measured], "seeds": [r.seed for r, _ in measured],
                        "values": values.tolist(), "censored": censored.tolist(), "iqm": float(stats.iqm(values)),
                        "iqm_is_lower_bound": is_lower_bound(values, censored, metric.higher_is_better),
                        "ci": [lo, hi], "median": float(np.median(values))})
        paired_values[algo] = dict(zip(pair_keys([r for r, _ in measured]), (v for _, v in measured)))
    pairs = []
    names = [m["algo"] for m in methods]
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            common = sorted(set(paired_values[a]) & set(paired_values[b]))
            if not common:
                continue
            seeds_a, seeds_b = [paired_values[a][k] for k in common], [paired_values[b][k] for k in common]
            known = [order_known(x, y, metric.higher_is_better) for x, y in zip(seeds_a, seeds_b)]
            test = stats.paired_test([x.value for x in seeds_a], [y.value if k else x.value
                                                                  for x, y, k in zip(seeds_a, seeds_b, known)],
                                     metric.higher_is_better)
            pairs.append({"a": a, "b": b, **dataclasses.asdict(test)})
    for pair, adjusted in zip(pairs, stats.holm([p["wilcoxon_p"] for p in pairs])):
        pair["holm_p"] = adjusted
        pair["significant"] = stats.significant(adjusted)
    return {"key": metric.key, "title": metric.title, "higher_is_better": metric.higher_is_better,
            "digits": metric.digits, "methods": methods, "pairs": pairs}


def compare(groups: dict[str, list[Run]]) -> dict:
    """Every metric's statistics per env, over the finished runs; the unfinished ones named."""
    finished = {algo: [r for r in runs if r.summary.get("status") == "ok"] for algo, runs in groups.items()}
    envs = sorted({env_of(r) for runs in finished.values() for r in runs})
    by_env = []
    for env in envs:
        env_groups = {algo: [r for r in runs if env_of(r) == env] for algo, runs in finished.items()}
        env_groups = {algo: runs for algo, runs in env_groups.items() if runs}
        by_env.append({"env_id": env, "metrics": [metric_stats(m, env_groups) for m in METRICS]})
    left_out = [r.path.name for runs in groups.values() for r in runs if r.summary.get("status") != "ok"]
    return {"reps": stats.REPS, "confidence": stats.CONFIDENCE, "alpha": stats.ALPHA, "left_out": left_out,
            "envs": by_env}


def _number(value: float, digits: int) -> str:
    return f"{value:,.{digits}f}".replace("-", "−")


def _p(value: float | None) -> str:
    return "-" if value is None else f"{value:.3g}"


def _verdict(pair: dict) -> str:
    if pair["wilcoxon_p"] is None:
        return "equal on every seed"
    if not pair["significant"]:
        return "not significant"
    return f"**{pair['a'] if pair['a_better'] > pair['b_better'] else pair['b']} better**"


def metric_lines(metric: dict) -> list[str]:
    digits, direction = metric["digits"], "higher" if metric["higher_is_better"] else "lower"
    if not metric["methods"]:
        return [f"#### {metric['title']} ({direction} is better)", "", "No run has a value.", ""]
    censored = any(any(m["censored"]) for m in metric["methods"])
    lines = [f"#### {metric['title']} ({direction} is better)", "",
             f"| method | runs | IQM [95 % CI] | median | per seed{' (≥: not solved, a lower bound)' if censored else ''} |",
             "|---|---|---|---|---|"]
    for m in metric["methods"]:
        seeds = ", ".join(f"s{s} {'≥' if c else ''}{_number(v, digits)}"
                          for s, v, c in zip(m["seeds"], m["values"], m["censored"]))
        lo, hi = m["ci"]
        lines.append(f"| {m['algo']} | {len(m['values'])} | {'≥' if m['iqm_is_lower_bound'] else ''}"
                     f"{_number(m['iqm'], digits)} [{_number(lo, digits)}, {_number(hi, digits)}] | "
                     f"{_number(m['median'], digits)} | {seeds} |")
    if metric["pairs"]:
        lines += ["", "| pair (a − b) | paired seeds | a better / tie or unknown / b better | median of a − b | Wilcoxon p "
                      "(smallest possible) | Holm-adjusted | paired t-test p | at 0.05 |",
                  "|---|---|---|---|---|---|---|---|"]
        for p in metric["pairs"]:
            lines.append(f"| {p['a']} − {p['b']} | {p['n']} | {p['a_better']} / {p['ties']} / {p['b_better']} | "
                         f"{_number(p['median_difference'], digits)} | {_p(p['wilcoxon_p'])} ({_p(p['smallest_p'])}) | "
                         f"{_p(p['holm_p'])} | {_p(p['ttest_p'])} | {_verdict(p)} |")
    return lines + [""]


def statistics_lines(result: dict) -> list[str]:
    """The report's statistics section, markdown."""
    lines = ["## Statistics across seeds", "",
             "- **IQM**: the interquartile mean of the runs, the mean of those left once the best and the worst "
             "quarter (⌊n/4⌋ runs each) are cut; below 4 runs, the mean.",
             f"- **[95 % CI]**: the percentile interval of the IQM over {result['reps']:,} bootstrap resamples of "
             "the seeds, seeded (the same runs give the same interval); it only resamples the "
             "runs there are, so below about 5 it is too narrow.",
             "- **≥**: a run that did not solve counts as the env steps, or the expert steps flown, it used: a "
             "lower bound. An IQM marked ≥ depends on such a run and would rise had it solved later.",
             "- **Within N expert steps flown**: a run's last evaluation by the time N steps were flown (its "
             "final one if it flew fewer); a run not evaluated by then has no value, and runs counts those that do.",
             "- **Pairs**: the same seeds of two methods, seed by seed; a seed where it is unknown which did "
             "better (both unsolved, or the unsolved one's bound already the better value) counts as a tie. "
             "Wilcoxon signed-rank, two-sided, tied seeds dropped; in brackets the smallest p its untied seeds "
             "allow (2/2^m: 0.25 with 3, 0.0625 with 5; below 6 seeds it cannot reach 0.05). Holm-adjusted over "
             "the pairs of one metric. The paired t-test's p beside it assumes normally distributed differences.",
             f"- **Verdict**: the Holm-adjusted Wilcoxon p against {result['alpha']:g}; above it, \"not "
             "significant\", which with few seeds says little either way: the test's power is low.", ""]
    if result["left_out"]:
        lines += [f"Left out, not finished: {', '.join(result['left_out'])}.", ""]
    for env in result["envs"]:
        lines += [f"### {env['env_id']}", ""]
        for metric in env["metrics"]:
            lines += metric_lines(metric)
    return lines


def write_statistics(groups: dict[str, list[Run]], out: Path) -> list[str]:
    """``statistics.json`` (the numbers) and ``statistics.md`` (the section) in ``out``; the section's lines."""
    result = compare(groups)
    (out / STATISTICS_JSON).write_text(json.dumps(result, indent=1) + "\n")
    lines = statistics_lines(result)
    (out / STATISTICS_MD).write_text("\n".join(lines) + "\n")
    return lines
