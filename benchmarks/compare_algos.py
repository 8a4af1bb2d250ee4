"""Full multi-process ``udwer run`` per (algorithm, seed), one after another; prints a comparison table.

Usage: python benchmarks/compare_algos.py --algos udwer,eq5,uniform --seeds 0,1,2 --steps 100000 --out runs/compare
A run whose summary.json exists is not redone.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
from pathlib import Path


def free_endpoint() -> str:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def run_one(algo: str, seed: int, steps: int, out: Path, extra: list[str]) -> dict:
    run_dir = out / f"{algo}-s{seed}"
    summary = run_dir / "summary.json"
    if not summary.exists():
        subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--algo", algo, "--seed", str(seed), "--steps",
                        str(steps), "--run-dir", str(run_dir), "--run-id", f"cmp-{algo}-s{seed}",
                        "--listen", free_endpoint(), "--no-progress", *extra], check=False)
    return json.loads(summary.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algos", default="udwer,eq5,uniform")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--out", type=Path, default=Path("runs/compare"))
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args()
    extra = [a for item in args.overrides for a in ("--set", item)]
    rows = []
    for algo in args.algos.split(","):
        results = [run_one(algo, int(seed), args.steps, args.out, extra) for seed in args.seeds.split(",")]
        solved = [r["solved_at_env_steps"] for r in results]
        finals = [r["final_eval"]["mean_return"] for r in results if r["final_eval"]]
        rows.append((algo, solved, finals, [r["expert_share"] for r in results], [r["wall_seconds"] for r in results]))
    print(f"{'algo':<8} {'solved at env steps (per seed)':<36} {'final eval (per seed)':<30} {'expert share':<14} wall s")
    for algo, solved, finals, shares, walls in rows:
        solved_txt = ", ".join("-" if s is None else f"{s // 1000}k" for s in solved)
        print(f"{algo:<8} {solved_txt:<36} {', '.join(f'{f:.0f}' for f in finals):<30} "
              f"{statistics.mean(shares):<14.3f} {statistics.mean(walls):.0f}")


if __name__ == "__main__":
    main()
