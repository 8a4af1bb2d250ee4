"""``udwer study``: every (method, seed) as a full run, resumable, then the report.

On the Zenoh bus each run is a multi-process job, one after the other (the roles of one already fill the
machine). On the in-memory bus (``--bus memory``) each run is one process and repeats exactly, so the
runs go in parallel, as many as there are usable cores, each logging to its ``logs/run.log``. A stop
(SIGINT or SIGTERM, to the study's process alone or to its whole group as Ctrl-C sends it) ends every
running run as interrupted: each worker watches the signals and the study's own stop from its start.
"""

from __future__ import annotations

import logging
import multiprocessing
import threading
import uuid
from concurrent.futures import FIRST_COMPLETED, CancelledError, ProcessPoolExecutor, wait
from multiprocessing.synchronize import Event
from pathlib import Path

from tqdm import tqdm

from deploy.launcher import Launcher, free_endpoint
from deploy.report import write_report
from learner.threads import usable_cores
from protocol.config import Config, ConfigError, load_config

log = logging.getLogger(__name__)


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` → [0, 1, 2, 3, 4]; ``"0,2,5"`` → [0, 2, 5]."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            lo, dash, hi = part.strip().partition("-")
            seeds += list(range(int(lo), int(hi) + 1)) if dash else [int(lo)]
    except ValueError as exc:
        raise ConfigError(f"--seeds {text!r}: expected e.g. 0-4 or 0,2,5") from exc
    if not seeds:
        raise ConfigError(f"--seeds {text!r}: no seeds")
    return seeds


def finished(run_dir: Path) -> bool:
    summary = run_dir / "summary.json"
    return summary.exists() and '"status": "ok"' in summary.read_text()


def run_config(algo: str, seed: int, config: str | None, overrides: list[str]) -> Config:
    return load_config(config, ["run.stop_when_solved=false", *overrides, f'run.algo="{algo}"', f"run.seed={seed}"])


_worker_stop: threading.Event | None = None
"""A worker's stop: its own SIGINT/SIGTERM, or the study's stop (:func:`start_worker`)."""


def start_worker(study_stop: Event) -> None:
    """A worker's first act: the signals handled (a Ctrl-C reaches every worker of the group), and the
    study's stop watched, which a signal to the study's process alone sets."""
    global _worker_stop
    from protocol.transport import stop_on_signals

    stop = _worker_stop = stop_on_signals()

    def forward() -> None:
        study_stop.wait()
        stop.set()

    threading.Thread(target=forward, name="study-stop", daemon=True).start()


def memory_job(algo: str, seed: int, out: Path, config: str | None, overrides: list[str]) -> dict:
    """One (method, seed) on the in-memory bus, in a worker process started by :func:`start_worker`; its
    summary."""
    from deploy.simulate import MemoryRun

    assert _worker_stop is not None, "start_worker ran in this worker"
    run_dir = out / f"{algo}-s{seed}"
    job = MemoryRun(run_config(algo, seed, config, overrides), f"study-{algo}-s{seed}", run_dir, overwrite=True,
                    stop=_worker_stop)
    handler = logging.FileHandler(run_dir / "logs" / "run.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    try:
        return job.run()
    finally:
        root.removeHandler(handler)
        handler.close()


def report_run(run_dir: Path, result: dict) -> bool:
    """Log one run's outcome; False if it was interrupted."""
    log.info("%s: %s, solved at %s, %.0f s", run_dir.name, result["status"], result["solved_at_env_steps"],
             result["wall_seconds"])
    if result["status"] == "interrupted":
        log.warning("study interrupted during %s; run the same command again to resume", run_dir.name)
        return False
    return True


class StudyFailed(RuntimeError):
    """Some runs of a study raised; the report of the others is written."""


def run_study(algos: list[str], seeds: list[int], out: Path, config: str | None, overrides: list[str],
              bus: str = "zenoh") -> Path | None:
    """Run what is not finished yet (a run with an ``ok`` summary is kept), then write the report.

    Returns the report's path, or None if a run was interrupted (SIGINT/SIGTERM): the study stops there.

    Every run gets the same budget; ``run.stop_when_solved`` is off unless ``overrides`` turn it on,
    so that the training-episode statistics of all methods cover the same number of steps.
    """
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(algo, seed) for seed in seeds for algo in algos if not finished(out / f"{algo}-s{seed}")]
    with tqdm(total=len(seeds) * len(algos), initial=len(seeds) * len(algos) - len(jobs), unit="run",
              desc="udwer study") as bar:
        if bus == "memory":
            failed = _in_parallel(jobs, out, config, overrides, bar)
            if failed is None:
                return None
            report = write_report([out], out)
            if failed:
                raise StudyFailed(f"{len(failed)} run(s) failed ({', '.join(failed)}; their logs say why); "
                                  f"the report {report} covers the others")
            return report
        for algo, seed in jobs:
            run_dir = out / f"{algo}-s{seed}"
            bar.set_postfix(run=run_dir.name)
            result = Launcher(run_config(algo, seed, config, overrides), f"study-{algo}-s{seed}-{uuid.uuid4().hex[:6]}",
                              run_dir, free_endpoint(), progress=False, overwrite=True).run()
            if not report_run(run_dir, result):
                return None
            bar.update()
    return write_report([out], out)


def _in_parallel(jobs: list[tuple[str, int]], out: Path, config: str | None, overrides: list[str],
                 bar: tqdm) -> list[str] | None:
    """Every job on the in-memory bus, one worker process per usable core; the names of the runs that
    raised, or None if the study was stopped.

    SIGINT or SIGTERM stops it: the runs not started yet are cancelled, the running ones end as
    interrupted (every worker is told), and so does a run already handed to a worker's queue, which
    can no longer be cancelled: the pool is not shut down before those end (shutting it down early
    left such a run's future pending for ever, and the study waiting on it). A run that raises is logged and named, and the
    others go on, so the report still covers them."""
    from protocol.transport import stop_on_signals

    stop = stop_on_signals()
    complete, cancelled, failed = True, False, []
    spawn = multiprocessing.get_context("spawn")
    study_stop = spawn.Event()
    with ProcessPoolExecutor(max_workers=min(usable_cores(), max(len(jobs), 1)), mp_context=spawn,
                             initializer=start_worker, initargs=(study_stop,)) as pool:
        futures = {pool.submit(memory_job, algo, seed, out, config, overrides): out / f"{algo}-s{seed}"
                   for algo, seed in jobs}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            for future in done:
                run_dir = futures[future]
                try:
                    result = future.result()
                except CancelledError:
                    continue
                except Exception:
                    log.exception("%s failed; the study goes on without it", run_dir.name)
                    failed.append(run_dir.name)
                else:
                    complete = report_run(run_dir, result) and complete
                bar.update()
            if stop.is_set() and not cancelled:
                log.warning("study stopped (signal %s); run the same command again to resume", stop.signal)
                study_stop.set()
                for future in pending:
                    future.cancel()
                cancelled = True
    return failed if complete and not cancelled else None
