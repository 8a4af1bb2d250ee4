"""When the launcher restarts a crashed process, and what a resumed run remembers of its earlier parts.

A role exits 0 only when the run is over for it (``stop`` or ``shutdown`` from the learner, the learner
when it has finished); a crash or kill -9 gives a non-zero code, and so does a signal that stopped it
(128 + the signal's number). The router has no end of its own: the launcher stops it last. So while the
run goes on, every role that exits with a non-zero code is restarted, and the router whatever its
code: the learner from its checkpoint and log, a training actor from its journal, the evaluator with
the result it had not had acknowledged, the expert as it is, the router on the same endpoint. A process that crashed more than
``MAX_RESTARTS`` times within ``RESTART_WINDOW_S`` is not restarted again (it fails the run); the k-th
crash within the window is restarted after ``BACKOFF_S · 2^(k−1)`` seconds, at most ``MAX_BACKOFF_S``
and at most half of ``transport.departure_grace_s``: an actor's liveliness token is gone from its crash
until its new incarnation declares one, and the learner takes an actor gone for the grace for a finished
one, so the other half is left for the new process to start (and for the router's restart, which drops
every token meanwhile).

One exit is never restarted: :data:`BAD_INPUT_EXIT`, a role that refused what it was given to start from (a
checkpoint, chunk log, journal or guidance dataset of another format: ``protocol.records.FormatError``).
It would refuse the same files at every restart, so the run fails at once, naming the role and its log.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

MAX_RESTARTS = 3
RESTART_WINDOW_S = 600.0
BACKOFF_S = 1.0
MAX_BACKOFF_S = 8.0
STRAGGLER_GRACE_S = 60.0
"""How long the roles may take to exit on their own once the learner has finished (it resends ``shutdown``
until their tokens are gone, for at most ``transport.departure_grace_s``: a role cut off longer lingers);
the launcher then ends them with SIGTERM."""
LAUNCH_FILE = "launch.json"
BAD_INPUT_EXIT = 65
"""A role's exit code when it refused its input files (sysexits' EX_DATAERR): restarting cannot help."""


def recent_crashes(crash_times: list[float], now: float) -> int:
    return sum(1 for t in crash_times if now - t < RESTART_WINDOW_S)


def backoff(crash_times: list[float], now: float, departure_grace_s: float) -> float:
    """The wait before restarting a process whose crashes (the latest included) were at ``crash_times``,
    in a run whose ``transport.departure_grace_s`` is ``departure_grace_s``."""
    return min(BACKOFF_S * 2 ** (recent_crashes(crash_times, now) - 1), MAX_BACKOFF_S, departure_grace_s / 2)


def restart_decision(exit_code: int | None, crash_times: list[float], now: float) -> str | None:
    """None if a process that just exited with ``exit_code`` (its crashes at ``crash_times``) is restarted,
    else why not."""
    if exit_code == BAD_INPUT_EXIT:
        return "it refused a file of another format: a restart would refuse it again"
    if recent_crashes(crash_times, now) > MAX_RESTARTS:
        return f"more than {MAX_RESTARTS} crashes within {RESTART_WINDOW_S:.0f} s"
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
