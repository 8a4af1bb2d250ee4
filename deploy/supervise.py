"""When the launcher restarts a crashed process, and what a resumed run remembers of its earlier parts.

Every role but the router is restarted when it exits with a non-zero code (a crash, kill -9): the
learner from its checkpoint and log, a training actor from its journal, the expert and the evaluator
as they are. Each process gets ``MAX_RESTARTS`` restarts, the k-th after ``BACKOFF_S · 2^(k−1)``
seconds (at most ``MAX_BACKOFF_S``), which stays below ``transport.departure_grace_s`` so the learner
does not take a restarting actor for a finished one.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

MAX_RESTARTS = 3
BACKOFF_S = 1.0
MAX_BACKOFF_S = 8.0
RESTARTED = {"learner", "actor", "expert", "evaluator"}
LAUNCH_FILE = "launch.json"


def backoff(restarts_so_far: int) -> float:
    return min(BACKOFF_S * 2**restarts_so_far, MAX_BACKOFF_S)


def restart_decision(role: str, restarts_so_far: int) -> str | None:
    """None if a process of ``role`` that crashed is restarted, else why not."""
    if role not in RESTARTED:
        return f"the {role} is not restarted"
    if restarts_so_far >= MAX_RESTARTS:
        return f"{MAX_RESTARTS} restarts used"
    return None


def write_launch(run_dir: Path, run_id: str, parts: list[dict]) -> None:
    """``launch.json``: the run id (``--resume`` reuses it) and one entry per part of the run so far."""
    tmp = run_dir / (LAUNCH_FILE + ".tmp")
    tmp.write_text(json.dumps({"run_id": run_id, "parts": parts}, indent=2))
    tmp.replace(run_dir / LAUNCH_FILE)


def read_launch(run_dir: Path) -> dict:
    path = run_dir / LAUNCH_FILE
    if not path.exists():
        raise FileNotFoundError(f"{run_dir} holds no udwer run to resume (no {LAUNCH_FILE})")
    return json.loads(path.read_text())


def part_record(started: float, status: str, processes: list[dict]) -> dict:
    return {"started": started, "wall_seconds": round(time.time() - started, 1), "status": status,
            "processes": processes}
