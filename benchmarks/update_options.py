"""The DDQN update with soft target updates and with CHAIN's churn term (``learner.target_tau``,
``learner.churn_weight``; docs/DECISIONS.md) beside the default update: the rows ``udwer bench`` prints
among its others.

    .venv/bin/python benchmarks/update_options.py [--quick]

Prints; asserts nothing. The hand-written update on one thread, updates per second of the process's CPU
(not of the wall clock: on a shared machine the slices it does not get would blur the ratio), best of
rounds alternating between the settings, batches of 128/256/512 drawn 16 per call from a full buffer
(1M rows; 20,000 with ``--quick``) as the learner draws them.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from deploy.bench import Sizes, bench_update_options, full_replay, part_main, update_option_rows  # noqa: E402


def measure(sizes: Sizes, out: dict) -> str:
    bench_update_options(full_replay(sizes.buffer, np.random.default_rng(0)), sizes, out)
    return f"{sizes.rounds} rounds of {sizes.budget_s} s each, {sizes.buffer:,} rows in the buffer"


if __name__ == "__main__":
    sys.exit(part_main(__doc__, measure, update_option_rows))
