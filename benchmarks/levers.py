"""Paired-seed comparison of settings ("levers") on the in-memory bus, counting a person's cost.

    .venv/bin/python benchmarks/levers.py run --name default --seeds 0-4 [--steps 30000] [--keep-going] [--set k=v ...]
    .venv/bin/python benchmarks/levers.py compare runs/levers/default.jsonl runs/levers/other.jsonl

``run`` runs the whole job per seed as ``udwer run --bus memory`` does (``deploy.simulate.MemoryRun``:
every role in one process, a seed repeats bit for bit), judged as every run is: the evaluator's screen
and full evaluations, solved at the first full one at or above the threshold, where the run stops (with
``--keep-going`` it runs on to ``--steps``: the greedy return of its final evaluation on a fixed
budget). Each seed appends one JSON line to ``--out`` (default ``runs/levers/<name>.jsonl``): env steps,
expert steps flown, handovers and attended steps at the solve (``summary.json``'s ``human_cost``; over
the run if it did not solve, or with ``--keep-going``), the final evaluation (with ``eval.deliver =
"best"`` the delivered weights', and which they are) and the last weights' own, the wall time, the
learner's trust in the expert (``summary.json``'s ``expert_trust``) and, of the training episodes after
the first ``UNTOUCHED_AFTER`` (``episodes.jsonl``), those with no expert step and the share of them that
landed (issue 20's target 5); its run directory is ``runs/levers/<name>/s<seed>``. A seed already in the
file is skipped.

``compare`` pairs the seeds two files share and prints per seed and as medians: env steps and steps
flown to solve (an unsolved seed counts as the step budget), the handovers, the untouched episodes'
landings and the trust, and the paired difference
with its spread, and the exact two-sided p-value of a paired sign-flip permutation test of the mean
difference (with 5 seeds the smallest possible is 2/32 = 0.0625); then the final greedy return's IQM in
each file and the report's paired tests of it (``deploy.stats.paired_test``: Wilcoxon signed-rank and the
paired t-test). Prints; asserts nothing.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from deploy.simulate import MemoryRun  # noqa: E402
from deploy.stats import iqm, paired_test  # noqa: E402
from deploy.study import parse_seeds  # noqa: E402
from protocol.config import load_config  # noqa: E402
from protocol.records import read_json_lines  # noqa: E402

log = logging.getLogger("levers")
UNTOUCHED_AFTER = 200
"""Issue 20's target 5 counts the episodes the expert did not touch from this many episodes on."""


def untouched(run_dir: Path) -> dict:
    """Of the training episodes after the first ``UNTOUCHED_AFTER`` (in the order the learner logged them),
    those without an expert step and the share of them that landed (None: no such episode)."""
    late = read_json_lines(run_dir / "episodes.jsonl")[0][UNTOUCHED_AFTER:]
    alone = [e for e in late if e["expert_steps"] == 0]
    landed = sum(e["outcome"] == "success" for e in alone)
    return {"episodes": len(late), "untouched": len(alone), "landed": landed / len(alone) if alone else None}


def evaluation_figures(record: dict | None) -> dict:
    record = record or {}
    return {"mean": record.get("mean_return"), "std": record.get("std_return"),
            "landed": record.get("outcomes", {}).get("success")}


def one_seed(name: str, overrides: list[str], seed: int, steps: int, keep_going: bool) -> dict:
    cfg = load_config(None, [f"run.steps={steps}", *overrides, f"run.seed={seed}",
                             f"run.stop_when_solved={str(not keep_going).lower()}"])
    started = time.monotonic()
    run_dir = Path("runs/levers") / name / f"s{seed}"
    summary = MemoryRun(cfg, f"{name}-s{seed}", run_dir, overwrite=True).run()
    cost = summary["human_cost"]
    at = cost["run"] if keep_going or cost["to_solve"] is None else cost["to_solve"]
    final = summary["final_eval"] or {}
    return {"seed": seed, "overrides": overrides, "steps": cfg.step_budget, "solved_at": summary["solved_at_env_steps"],
            "flown": at["flown"], "handovers": at["handovers"], "attended": at["attended"],
            "final": evaluation_figures(final), "delivered": {"deliver": cfg.eval.deliver,
                                                               "version": final.get("weight_version"),
                                                               "env_steps": final.get("env_steps")},
            "last": evaluation_figures(summary["last_eval"]),
            "evals": summary["evals"], "wall_seconds": round(time.monotonic() - started, 1),
            "trust": summary["expert_trust"], "untouched_after": untouched(run_dir)}


def run_command(args: argparse.Namespace) -> None:
    out = Path(args.out or f"runs/levers/{args.name}.jsonl")
    out.parent.mkdir(parents=True, exist_ok=True)
    done = {json.loads(line)["seed"] for line in out.read_text().splitlines()} if out.exists() else set()
    for seed in parse_seeds(args.seeds):
        if seed in done:
            continue
        record = one_seed(args.name, args.set, seed, args.steps, args.keep_going)
        with out.open("a") as f:
            f.write(json.dumps({"name": args.name, **record}) + "\n")
        print(f"{args.name} seed {seed}: solved at {record['solved_at']}, flown {record['flown']}, "
              f"handovers {record['handovers']}, {record['wall_seconds']:.0f} s", flush=True)


def load(path: str) -> dict[int, dict]:
    return {r["seed"]: r for r in map(json.loads, Path(path).read_text().splitlines())}


def sign_flip_p(diff: list[float]) -> float:
    """Exact two-sided p of the paired permutation test: the share of the 2^n sign patterns whose mean
    difference is at least as far from 0 as the observed one."""
    observed = abs(sum(diff))
    patterns = list(itertools.product((1, -1), repeat=len(diff)))
    return sum(abs(sum(s * d for s, d in zip(signs, diff))) >= observed - 1e-9 for signs in patterns) / len(patterns)


def compare_command(args: argparse.Namespace) -> None:
    a, b = load(args.base), load(args.other)
    seeds = sorted(set(a) & set(b))
    solved = lambda r: r["solved_at"] if r["solved_at"] is not None else r["steps"]  # noqa: E731
    print(f"{args.base} vs {args.other}, seeds {seeds}")
    print("seed | env steps to solve | flown | handovers | attended | final greedy (landed of 100)")
    for s in seeds:
        print(f"{s} | {solved(a[s])} → {solved(b[s])} | {a[s]['flown']} → {b[s]['flown']} | "
              f"{a[s]['handovers']} → {b[s]['handovers']} | {a[s]['attended']} → {b[s]['attended']} | "
              f"{a[s]['final']['mean']} ({a[s]['final']['landed']}) → {b[s]['final']['mean']} ({b[s]['final']['landed']})")
    for s in seeds:
        late = [r.get("untouched_after") or {} for r in (a[s], b[s])]
        trust = [(r.get("trust") or {}).get("pass_share") for r in (a[s], b[s])]
        print(f"{s} | untouched after episode {UNTOUCHED_AFTER}: {late[0].get('untouched')} landed {late[0].get('landed')}"
              f" → {late[1].get('untouched')} landed {late[1].get('landed')} | Q-filter pass share {trust[0]} → {trust[1]}")
    for key, get in (("env steps to solve", solved), ("flown", lambda r: r["flown"]),
                     ("handovers", lambda r: r["handovers"]), ("attended", lambda r: r["attended"]),
                     ("final greedy", lambda r: r["final"]["mean"]),
                     ("last weights' greedy", lambda r: r["last"]["mean"] if (r.get("last") or {}).get("mean") is not None
                      else r["final"]["mean"])):
        base, other = [get(a[s]) for s in seeds], [get(b[s]) for s in seeds]
        diff = [o - x for x, o in zip(base, other)]
        line = (f"{key}: median {statistics.median(base):,.0f} → {statistics.median(other):,.0f}; paired difference "
                f"median {statistics.median(diff):+,.0f} (min {min(diff):+,.0f}, max {max(diff):+,.0f}), "
                f"{sum(d < 0 for d in diff)}/{len(diff)} seeds lower")
        print(f"{line}, sign-flip p = {sign_flip_p(diff):.3f}")
    finals = [np.array([r[s]["final"]["mean"] for s in seeds]) for r in (a, b)]
    paired = paired_test(finals[1], finals[0], higher_is_better=True)
    print(f"final greedy IQM {iqm(finals[0]):.1f} → {iqm(finals[1]):.1f}; the second higher on {paired.a_better} of "
          f"{paired.n} seeds, Wilcoxon p = {fmt_p(paired.wilcoxon_p)}, paired t-test p = {fmt_p(paired.ttest_p)}")


def fmt_p(p: float | None) -> str:
    return "-" if p is None else f"{p:.3g}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run")
    run.add_argument("--name", required=True)
    run.add_argument("--seeds", default="0-4")
    run.add_argument("--steps", type=int, default=30_000)
    run.add_argument("--set", action="append", default=[])
    run.add_argument("--keep-going", action="store_true", help="run to --steps even once solved; a final evaluation")
    run.add_argument("--out")
    compare = commands.add_parser("compare")
    compare.add_argument("base")
    compare.add_argument("other")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    (run_command if args.command == "run" else compare_command)(args)


if __name__ == "__main__":
    main()
