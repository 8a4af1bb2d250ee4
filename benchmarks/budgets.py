"""The budget comparison of issue 20 in one table: per expert budget, every method's final greedy return and
landings (IQM [95 % CI] across seeds) and how ``udwer`` compares with each, paired on the same seeds.

    .venv/bin/python benchmarks/budgets.py runs/budget500 runs/budget1000 runs/budget2500 [--against udwer]

Each argument is a study directory (``udwer study --out DIR``) whose runs all had one budget: the table
reads ``control.expert_budget`` (``bc.steps`` for ``bc``) from the runs' summaries, and refuses a
directory whose runs disagree. ``udwer report DIR`` (run by the study at its end) must have written
``DIR/statistics.json``; the numbers are that file's, so this table and each study's report agree. Prints
markdown; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from deploy.comparison import STATISTICS_JSON  # noqa: E402


def budget_of(study: Path) -> int:
    budgets = set()
    for summary in study.glob("*/summary.json"):
        cfg = json.loads(summary.read_text())["config"]
        budgets.add(cfg["bc"]["steps"] if cfg["run"]["algo"] == "bc" else cfg["control"]["expert_budget"])
    if len(budgets) != 1:
        raise SystemExit(f"{study}: its runs have budgets {sorted(map(str, budgets))}, not one")
    return int(budgets.pop())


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


def table(studies: list[Path], ours: str) -> list[str]:
    lines = [f"| budget (steps flown) | method | seeds | final greedy return, IQM [95 % CI] | landed of 100, IQM [95 % CI] | "
             f"{ours} − method: seeds {ours} better / tie / worse, median difference, Holm-adjusted Wilcoxon p |",
             "|---|---|---|---|---|---|"]
    for study in sorted(studies, key=budget_of):
        stats = json.loads((study / STATISTICS_JSON).read_text())
        returns, landed = metric(stats, "final_return"), metric(stats, "final_successes")
        by_algo = {m["algo"]: m for m in landed["methods"]}
        for m in returns["methods"]:
            pair = "" if m["algo"] == ours else pair_cell(returns["pairs"], ours, m["algo"])
            lines.append(f"| {budget_of(study):,} | {m['algo']} | {len(m['values'])} | {cell(m, 1)} | "
                         f"{cell(by_algo.get(m['algo']), 1)} | {pair} |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("studies", nargs="+", type=Path, help="study directories, one budget each")
    parser.add_argument("--against", default="udwer", help="the method the others are paired against")
    args = parser.parse_args()
    for study in args.studies:
        if not (study / STATISTICS_JSON).exists():
            raise SystemExit(f"{study}: no {STATISTICS_JSON}; run `udwer report {study}` first")
    print("\n".join(table(args.studies, args.against)))


if __name__ == "__main__":
    main()
