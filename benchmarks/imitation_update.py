"""The imitation baselines' update alone (``bc``, ``thrifty``, ``hgdagger``): updates/s of the hand-written
update beside the autograd one, the rows ``udwer bench`` prints among its others.

    .venv/bin/python benchmarks/imitation_update.py [--quick]

Prints; asserts nothing. One core, best of alternating rounds, batches of 128/256/512 expert rows drawn
16 per call as the learner draws them.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from deploy.bench import Sizes, bench_imitation, imitation_rows, part_main  # noqa: E402


def measure(sizes: Sizes, out: dict) -> str:
    bench_imitation(sizes, out)
    return f"{out['imitation_expert_rows']:,} expert rows in the buffer"


if __name__ == "__main__":
    sys.exit(part_main(__doc__, measure, imitation_rows))
