"""The imitation baselines' update alone (``bc``, ``thrifty``, ``hgdagger``): updates/s of the hand-written
update beside the autograd one, the rows ``udwer bench`` prints among its others.

    .venv/bin/python benchmarks/imitation_update.py [--quick]

Prints; asserts nothing. One core, best of alternating rounds, batches of 128/256/512 expert rows drawn
16 per call as the learner draws them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from deploy.bench import HEADER, Sizes, aligned, bench_imitation, imitation_rows  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short rounds (a smoke run)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out: dict = {}
    bench_imitation(Sizes(args.quick), out)
    print(aligned([HEADER, *imitation_rows(out)]))
    print(f"({out['imitation_expert_rows']:,} expert rows in the buffer; torch {torch.__version__})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
