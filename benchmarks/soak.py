"""Soak: a long ``udwer run`` with a process killed (SIGKILL) every few minutes; memory, losses, duplicates.

    .venv/bin/python benchmarks/soak.py --minutes 60 --fault-every 180 --out /tmp/soak [--actors 2]
        [--faults actor,learner,expert,evaluator,router]

Faults cycle through the roles of ``--faults`` (all by default): training actor 0, the learner, the expert,
the evaluator, the router. Every 10 s the resident memory of each process is sampled (``soak.jsonl``,
plotted in ``soak.png``). At the end the run is interrupted (SIGINT) and the books are closed independently
of the learner's own counters:

- duplicated: rows of the learner's last checkpoint (written on SIGINT) equal to another row;
- lost: env steps the actors took (their journals) minus rows the learner stored minus rows still held
  in the journals for the resumed run (unacknowledged chunks, rows formed but not yet chunked);
- evaluations: lines of ``evals.jsonl`` and how many of them repeat an evaluation already logged;
- protocol errors, restarts, aborted episodes, redone updates from ``summary.json``.

Not in CI: it runs as long as it is told. Loopback only; it stops by itself.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from actors.journal import Journal  # noqa: E402
from deploy.launcher import free_endpoint  # noqa: E402
from learner.durable import read_checkpoint  # noqa: E402
from protocol.codec import decode  # noqa: E402
from protocol.messages import TransitionChunk  # noqa: E402

FAULTS = [("actor", "0"), ("learner", "0"), ("expert", "0"), ("evaluator", "eval"), ("router", "0")]


def processes(run_dir: Path) -> list[dict]:
    try:
        return json.loads((run_dir / "processes.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return []


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except FileNotFoundError:
        return None
    return None


def last_metrics(run_dir: Path) -> dict:
    path = run_dir / "metrics.jsonl"
    lines = path.read_text().splitlines() if path.exists() else []
    for line in reversed(lines):
        try:
            return json.loads(line)
        except json.JSONDecodeError:
            continue
    return {}


def repeated_rows(columns: dict[str, np.ndarray], size: int) -> int:
    parts = [np.ascontiguousarray(c[:size]).reshape(size, -1).view(np.uint8) for c in columns.values()]
    rows = np.ascontiguousarray(np.concatenate(parts, axis=1))
    return int(size - np.unique(rows.view(np.dtype((np.void, rows.shape[1]))).ravel()).size)


def chunk_rows(payload: bytes) -> int:
    return len(decode(payload, TransitionChunk))


def books(run_dir: Path, summary: dict, obs_dim: int) -> dict:
    state = read_checkpoint(sorted((run_dir / "checkpoints").glob("state-*.ckpt"))[-1])["core"]
    replay, ledgers = state["replay"], state["ledgers"]
    held, steps = 0, 0
    for path in sorted((run_dir / "journal").glob("actor-*.journal")):
        restored = Journal(path, obs_dim).restored
        if restored is None:
            continue
        ledger = ledgers[int(path.stem.split("-")[1])]
        steps += restored.progress.steps
        held += len(restored.rows) + sum(chunk_rows(p) for seq, p in restored.unacked.items()
                                         if seq >= ledger["contiguous"] and seq not in ledger["received"])
    stored = int(replay["inserted"])
    evals = [(e["weight_version"], e["episodes"], e["final"])
             for e in map(json.loads, (run_dir / "evals.jsonl").read_text().splitlines())]
    return {"actor_env_steps": steps, "stored": stored, "held_in_journals": held,
            "lost": steps - stored - held, "duplicated": repeated_rows(replay["columns"], int(replay["size"])),
            "evals_logged": len(evals), "evals_duplicated": len(evals) - len(set(evals)),
            "reported_aborted": summary.get("aborted"), "restarts": summary.get("restarts"),
            "protocol_errors": summary.get("protocol_errors"), "redone_updates": summary.get("redone_updates")}


def plot_memory(samples: list[dict], faults: list[dict], path: Path) -> None:
    """Resident memory of every process over the soak, with a line at each injected fault."""
    fig, ax = plt.subplots(figsize=(9, 4.5))
    names = sorted({name for s in samples for name in s["rss_mb"]})
    for name in names:
        points = [(s["t"] / 60, s["rss_mb"].get(name)) for s in samples]
        ax.plot([t for t, v in points if v], [v for t, v in points if v], label=name)
    for fault in faults:
        ax.axvline(fault["t"] / 60, color="grey", lw=0.6, ls=":")
        ax.text(fault["t"] / 60, ax.get_ylim()[1], fault["killed"].split("-")[0], rotation=90, va="top", ha="right",
                fontsize=7, color="grey")
    ax.set_xlabel("minutes (dotted: a process killed with SIGKILL)")
    ax.set_ylabel("resident memory, MB")
    ax.legend(loc="upper left", fontsize=8, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--fault-every", type=float, default=180.0, help="seconds between injected faults")
    parser.add_argument("--out", type=Path, default=Path("/tmp/udwer-soak"))
    parser.add_argument("--buffer", type=int, default=50_000, help="learner.buffer_size (small: the ring wraps)")
    parser.add_argument("--actors", type=int, default=2)
    parser.add_argument("--faults", default=",".join(role for role, _ in FAULTS),
                        help="comma-separated roles to kill in turn")
    args = parser.parse_args()
    faulted = [(role, ident) for role, ident in FAULTS if role in args.faults.split(",")]
    run_dir = args.out / "run"
    args.out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "deploy.cli", "run", "--actors", str(args.actors), "--steps", "100000000", "--listen",
           free_endpoint(), "--run-id", f"soak-{uuid.uuid4().hex[:8]}", "--run-dir", str(run_dir), "--overwrite",
           "--no-progress", "--set", f"learner.buffer_size={args.buffer}", "--set", "learner.checkpoint_every=2000",
           "--set", "eval.every_steps=20000", "--set", "eval.episodes=10", "--set", "eval.screen_episodes=3",
           "--set", "run.stop_when_solved=false"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=open(args.out / "udwer.out", "w"), stderr=subprocess.STDOUT,
                            start_new_session=True)
    samples, faults = [], []
    start = time.monotonic()
    next_fault, next_sample, k = start + args.fault_every, start, 0
    try:
        while time.monotonic() - start < args.minutes * 60 and proc.poll() is None:
            now = time.monotonic()
            if now >= next_sample:
                m = last_metrics(run_dir)
                sample = {"t": round(now - start, 1), "env_steps": m.get("env_steps", 0),
                          "rss_mb": {f"{r['role']}-{r['id']}": rss_mb(r["pid"]) for r in processes(run_dir)}}
                samples.append(sample)
                with (args.out / "soak.jsonl").open("a") as fh:
                    fh.write(json.dumps(sample) + "\n")
                next_sample = now + 10
            if now >= next_fault:
                role, ident = faulted[k % len(faulted)]
                k += 1
                (record,) = [r for r in processes(run_dir) if r["role"] == role and r["id"] == ident]
                os.kill(record["pid"], signal.SIGKILL)
                faults.append({"t": round(now - start, 1), "killed": f"{role}-{ident}",
                               "env_steps": last_metrics(run_dir).get("env_steps", 0)})
                print(f"{faults[-1]['t']:7.0f} s  SIGKILL {role} {ident}", flush=True)
                next_fault = now + args.fault_every
            time.sleep(1)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()
    summary = json.loads((run_dir / "summary.json").read_text())
    result = {"minutes": args.minutes, "exit_code": proc.returncode, "faults": faults,
              "books": books(run_dir, summary, obs_dim=8), "env_steps": summary["env_steps"],
              "rss_mb_first_last": {name: (samples[1]["rss_mb"].get(name), samples[-1]["rss_mb"].get(name))
                                    for name in samples[-1]["rss_mb"]} if len(samples) > 1 else {},
              "rss_mb_max": {name: max(s["rss_mb"].get(name) or 0 for s in samples) for name in samples[-1]["rss_mb"]}}
    (args.out / "result.json").write_text(json.dumps(result, indent=2))
    plot_memory(samples, faults, args.out / "soak.png")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
