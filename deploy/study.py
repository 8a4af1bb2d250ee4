"""``udwer study``: every (method, seed) as a full multi-process run, resumable, then the report."""

from __future__ import annotations

import logging
import uuid
from pathlib import Path

from tqdm import tqdm

from deploy.launcher import Launcher, free_endpoint
from deploy.report import write_report
from protocol.config import ConfigError, load_config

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


def run_study(algos: list[str], seeds: list[int], out: Path, config: str | None, overrides: list[str]) -> Path | None:
    """Run what is not finished yet (a run with an ``ok`` summary is kept), then write the report.

    Returns the report's path, or None if a run was interrupted (SIGINT/SIGTERM): the study stops there.

    Every run gets the same budget; ``run.stop_when_solved`` is off unless ``overrides`` turn it on,
    so that the training-episode statistics of all methods cover the same number of steps.
    """
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(algo, seed) for seed in seeds for algo in algos]
    with tqdm(total=len(jobs), unit="run", desc="udwer study") as bar:
        for algo, seed in jobs:
            run_dir = out / f"{algo}-s{seed}"
            summary = run_dir / "summary.json"
            if summary.exists() and '"status": "ok"' in summary.read_text():
                bar.update()
                continue
            cfg = load_config(config, ["run.stop_when_solved=false", *overrides,
                                       f'run.algo="{algo}"', f"run.seed={seed}"])
            bar.set_postfix(run=run_dir.name)
            result = Launcher(cfg, f"study-{algo}-s{seed}-{uuid.uuid4().hex[:6]}", run_dir, free_endpoint(),
                              progress=False, overwrite=True).run()
            log.info("%s: %s, solved at %s, %.0f s", run_dir.name, result["status"], result["solved_at_env_steps"],
                     result["wall_seconds"])
            if result["status"] == "interrupted":
                log.warning("study interrupted during %s; run the same command again to resume", run_dir.name)
                return None
            bar.update()
    return write_report([out], out)
