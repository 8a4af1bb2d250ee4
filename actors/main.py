"""Entry points of the actor processes (``udwer actor`` and ``udwer actor --eval``)."""

from __future__ import annotations

import logging
from pathlib import Path

import zenoh

from actors.evaluator import EvaluationActor
from actors.policy import one_blas_thread
from actors.runner import TrainingActor
from protocol.config import Config
from protocol.keys import Keys
from protocol.transport import ZenohBus, session_config, stop_on_signals

log = logging.getLogger(__name__)


def main(cfg: Config, run_id: str, connect: list[str], process: int, evaluate: bool = False,
         zenoh_config: str | None = None, journal: str | None = None) -> int:
    stop = stop_on_signals()
    keys = Keys(run_id)
    with one_blas_thread(), zenoh.open(session_config("client", connect=connect, config_file=zenoh_config)) as session:
        journal_dir = Path(journal) if journal else None
        bus = ZenohBus(session)
        actor = (EvaluationActor(cfg, bus, keys, stop, journal_dir) if evaluate else
                 TrainingActor(cfg, bus, keys, process, stop, journal_dir))
        try:
            actor.run()
        finally:
            actor.close()
            bus.close()
    return stop.exit_code()
