"""The budget comparison of issue 20 in one table: per expert budget, every method's final greedy return and
landings (IQM [95 % CI] across seeds) and how ``udwer`` compares with each, paired on the same seeds.

    .venv/bin/python benchmarks/budgets.py runs/budget500 runs/budget1000 runs/budget2500 [--against udwer] [--plot FILE]
    .venv/bin/python benchmarks/budgets.py runs/levers/*.jsonl [--against udwer] [--plot FILE]

Each argument is a study directory (``udwer study --out DIR``) whose runs all had one budget, or a file
of ``benchmarks/levers.py run`` (one method at one budget, each line a seed). The budget is
``control.expert_budget`` (``bc.steps`` for ``bc``), read from the runs' summaries or the file's
overrides; a directory whose runs disagree is refused, as are two studies of one budget, two files of
one method and budget, and a budget given both ways. A study's numbers are its ``DIR/statistics.json``
(``udwer report DIR``, run by the study at its end, must have written it), so this table and each
study's report agree; a file's are computed here by the same code (``deploy.comparison.metric_stats``).
Prints markdown; asserts nothing. ``--plot`` also draws the final greedy return (the delivered policy's,
``eval.deliver``) against the budget, one line per method that ran at every budget (its IQM, the 95 %
interval as a band): the picture of what each step a person flies buys.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from deploy.comparison import METRICS, STATISTICS_JSON, metric_stats  # noqa: E402
from deploy.report import Run  # noqa: E402
from protocol.config import load_config  # noqa: E402

FILE_METRICS = [m for m in METRICS if m.key in ("final_return", "final_successes")]


def budget_in(algo: str, bc_steps: int, expert_budget: int | str) -> int:
    budget = bc_steps if algo == "bc" else expert_budget
    if not isinstance(budget, int):
        raise SystemExit(f"a budget in seconds ({budget!r}) has no place on this table's axis of steps flown")
    return budget


def budget_of(study: Path) -> int:
    budgets = set()
    for summary in study.glob("*/summary.json"):
        cfg = json.loads(summary.read_text())["config"]
        budgets.add(budget_in(cfg["run"]["algo"], cfg["bc"]["steps"], cfg["control"]["expert_budget"]))
    if len(budgets) != 1:
        raise SystemExit(f"{study}: its runs have budgets {sorted(budgets)}, not one")
    return budgets.pop()


def as_eval(figures: dict | None, episodes: int) -> dict | None:
    """A levers file's figures of one evaluation (``benchmarks/levers.py``'s ``evaluation_figures``) as
    the summary's record of it."""
    if not figures or figures.get("mean") is None:
        return None
    return {"mean_return": figures["mean"], "episodes": episodes, "outcomes": {"success": figures["landed"]}}


def levers_runs(path: Path) -> tuple[int, str, str, list[Run]]:
    """A levers file's budget, method, env and seeds, each seed a run whose summary holds its final
    (delivered) evaluation."""
    runs, keys = [], set()
    for line in path.read_text().splitlines():
        record = json.loads(line)
        cfg = load_config(None, record["overrides"])
        keys.add((budget_in(cfg.run.algo, cfg.bc.steps, cfg.control.expert_budget), cfg.run.algo, cfg.run.env_id))
        summary = {"final_eval": as_eval(record["final"], cfg.eval.episodes)}
        runs.append(Run(path / f"s{record['seed']}", cfg.run.algo, record["seed"], summary, []))
    if len(keys) != 1:
        raise SystemExit(f"{path}: its seeds have budgets, methods and envs {sorted(keys)}, not one")
    budget, algo, env = keys.pop()
    return budget, algo, env, runs


def load(sources: list[Path]) -> dict[int, dict]:
    """Each budget's statistics (a study's ``statistics.json``, or computed from the levers files of that
    budget), in budget order."""
    by_budget: dict[int, dict] = {}
    files: dict[int, dict[str, list[Run]]] = {}
    envs = set()
    for source in sources:
        if source.suffix == ".jsonl":
            budget, algo, env, runs = levers_runs(source)
            envs.add(env)
            if len(envs) > 1:
                raise SystemExit(f"{source}: the files are of envs {sorted(envs)}; one table is of one env")
            if algo in files.setdefault(budget, {}):
                raise SystemExit(f"{source}: a second file of {algo} at budget {budget:,}")
            files[budget][algo] = runs
            continue
        if not (source / STATISTICS_JSON).exists():
            raise SystemExit(f"{source}: no {STATISTICS_JSON}; run `udwer report {source}` first")
        budget = budget_of(source)
        if budget in by_budget:
            raise SystemExit(f"{source}: a second study of budget {budget:,}")
        by_budget[budget] = json.loads((source / STATISTICS_JSON).read_text())
    for budget, groups in files.items():
        if budget in by_budget:
            raise SystemExit(f"budget {budget:,} is given both as a study and as levers files")
        by_budget[budget] = {"envs": [{"metrics": [metric_stats(m, groups) for m in FILE_METRICS]}]}
    return dict(sorted(by_budget.items()))


def metric(stats: dict, key: str) -> dict:
    envs = stats["envs"]
    if len(envs) != 1:
        raise SystemExit(f"expected one env per study, got {[e['env_id'] for e in envs]}")
    return next(m for m in envs[0]["metrics"] if m["key"] == key)


def cell(m: dict | None, digits: int) -> str:
    if m is None:
        return "-"
    lo, hi = m["ci"]
    return f"{m['iqm']:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def pair_cell(pairs: list[dict], ours: str, other: str) -> str:
    for p in pairs:
        if {p["a"], p["b"]} == {ours, other}:
            mine, theirs = (p["a_better"], p["b_better"]) if p["a"] == ours else (p["b_better"], p["a_better"])
            sign = 1 if p["a"] == ours else -1
            holm = "-" if p["holm_p"] is None else f"{p['holm_p']:.3g}"
            return f"{mine}/{p['ties']}/{theirs}, {sign * p['median_difference']:+.1f}, Holm p {holm}"
    return "-"


def table(by_budget: dict[int, dict], ours: str) -> list[str]:
    lines = [f"| budget (steps flown) | method | seeds | final greedy return, IQM [95 % CI] | landed of 100, IQM [95 % CI] | "
             f"{ours} − method: seeds {ours} better / tie / worse, median difference, Holm-adjusted Wilcoxon p |",
             "|---|---|---|---|---|---|"]
    for budget, stats in by_budget.items():
        returns, landed = metric(stats, "final_return"), metric(stats, "final_successes")
        by_algo = {m["algo"]: m for m in landed["methods"]}
        for m in returns["methods"]:
            pair = "" if m["algo"] == ours else pair_cell(returns["pairs"], ours, m["algo"])
            lines.append(f"| {budget:,} | {m['algo']} | {len(m['values'])} | {cell(m, 1)} | "
                         f"{cell(by_algo.get(m['algo']), 1)} | {pair} |")
    return lines


def plot(by_budget: dict[int, dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per_budget = {b: {m["algo"]: m for m in metric(stats, "final_return")["methods"]} for b, stats in by_budget.items()}
    budgets = list(per_budget)
    everywhere = [a for a in per_budget[budgets[0]] if all(a in per_budget[b] for b in budgets)]
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for algo in everywhere:
        ms = [per_budget[b][algo] for b in budgets]
        seeds = sorted({len(m["values"]) for m in ms})
        line, = ax.plot(budgets, [m["iqm"] for m in ms], marker="o",
                        label=f"{algo} ({'-'.join(map(str, seeds))} seeds)")
        ax.fill_between(budgets, [m["ci"][0] for m in ms], [m["ci"][1] for m in ms], color=line.get_color(), alpha=0.15)
    ax.axhline(200, color="grey", linestyle=":", linewidth=1, label="solved (200)")
    ax.set_xscale("log")
    ax.set_xticks(budgets, [f"{b:,}" for b in budgets])
    ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    ax.set_xlabel("expert budget: steps flown (log scale)")
    ax.set_ylabel("final greedy return (IQM over seeds)")
    ax.set_title("What a person's flying buys: final greedy return against the expert budget\n"
                 "line: IQM across seeds; band: its 95 % stratified-bootstrap interval")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sources", nargs="+", type=Path,
                        help="study directories, one budget each, or levers files, one method and budget each")
    parser.add_argument("--against", default="udwer", help="the method the others are paired against")
    parser.add_argument("--plot", type=Path, help="also draw the final greedy return against the budget (PNG)")
    args = parser.parse_args()
    by_budget = load(args.sources)
    print("\n".join(table(by_budget, args.against)))
    if args.plot:
        plot(by_budget, args.plot)


if __name__ == "__main__":
    main()
