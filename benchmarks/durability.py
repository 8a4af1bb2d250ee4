"""What durability costs the learner: checkpoint size and time for a full replay, recovery time, and the
chunk log's cost per update.

    .venv/bin/python benchmarks/durability.py [--rows 1000000] [--dir /tmp/udwer-durability]

Prints; asserts nothing. The per-update overhead is the log's cost per chunk (encode, append, fsync or
flush) spread over the updates a chunk pays for (``chunk_size`` at one update per insert), plus a
checkpoint's time spread over ``learner.checkpoint_every`` updates.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from learner.core import LearnerCore  # noqa: E402
from learner.durable import DurableStore, learner_state, rebuild  # noqa: E402
from protocol.codec import encode  # noqa: E402
from protocol.config import load_config  # noqa: E402
from protocol.messages import TransitionChunk  # noqa: E402

OBS_DIM, N_ACTIONS = 8, 4


def chunk(seq: int, rows: int, rng: np.random.Generator) -> TransitionChunk:
    f = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return TransitionChunk(actor_id=0, seq=seq, obs=f(rows, OBS_DIM), action=rng.integers(0, N_ACTIONS, rows),
                           reward=f(rows), next_obs=f(rows, OBS_DIM), terminated=np.zeros(rows, bool),
                           truncated=np.zeros(rows, bool), discount=np.full(rows, 0.97, np.float32),
                           b=np.abs(f(rows)), source=(rng.random(rows) < 0.1).astype(np.int8),
                           agent_action=rng.integers(0, N_ACTIONS, rows), policy_version=np.zeros(rows, np.int64),
                           episode=np.zeros(rows, np.int64))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--dir", type=Path, default=Path("/tmp/udwer-durability"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(None, [f"learner.buffer_size={args.rows}"])
    L, chunk_size = cfg.learner, cfg.transport.chunk_size
    rng = np.random.default_rng(0)
    core = LearnerCore(cfg, OBS_DIM, N_ACTIONS)
    for seq in range(args.rows // chunk_size):
        core.ingest(chunk(seq, chunk_size, rng))
    print(f"replay: {core.replay.size:,} rows, default network {cfg.network.hidden}")

    start = time.perf_counter()
    core.train(200)
    update_s = (time.perf_counter() - start) / 200
    print(f"update: {update_s * 1e3:.2f} ms")

    for mode in ("fsync", "flush"):
        shutil.rmtree(args.dir, ignore_errors=True)
        store = DurableStore(args.dir, mode)
        store.recover()
        payloads = [encode(chunk(10_000_000 + i, chunk_size, rng)) for i in range(200)]
        start = time.perf_counter()
        for payload in payloads:
            store.log_chunk(payload)
            store.sync()
        per_chunk = (time.perf_counter() - start) / len(payloads)
        store.close()
        print(f"log, {mode}: {per_chunk * 1e3:.2f} ms per chunk of {chunk_size} rows = "
              f"{per_chunk / chunk_size * 1e6:.0f} µs per update at one update per insert "
              f"({100 * per_chunk / chunk_size / update_s:.1f} % of an update)")

    shutil.rmtree(args.dir, ignore_errors=True)
    store = DurableStore(args.dir)
    store.recover()
    start = time.perf_counter()
    state = learner_state(core, 0)
    snapshot_s = time.perf_counter() - start
    store.checkpoint(state)
    print(f"checkpoint: {store.checkpoint_bytes / 1e6:.1f} MB; snapshot (in the loop) {snapshot_s:.2f} s, "
          f"write in the background {store.checkpoint_seconds:.2f} s; every {L.checkpoint_every:,} updates the "
          f"loop pays {snapshot_s / L.checkpoint_every * 1e6:.0f} µs per update "
          f"({100 * snapshot_s / L.checkpoint_every / update_s:.1f} % of an update)")
    store.close()
    start = time.perf_counter()
    fresh = LearnerCore(cfg, OBS_DIM, N_ACTIONS)
    rebuild(fresh, DurableStore(args.dir).recover())
    print(f"recovery (read, verify, load): {time.perf_counter() - start:.2f} s for {fresh.replay.size:,} rows")
    shutil.rmtree(args.dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
