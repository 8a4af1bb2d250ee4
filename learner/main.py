"""Entry point of ``udwer learner``."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import zenoh

from learner.service import Learner
from protocol.config import Config
from protocol.keys import Keys
from protocol.transport import ZenohBus, session_config, stop_on_signals

log = logging.getLogger(__name__)


def main(cfg: Config, run_id: str, connect: list[str], run_dir: str, zenoh_config: str | None = None) -> int:
    """Run the learner; once it has checkpointed and closed its session, the process ends at once: the
    interpreter's teardown of torch takes seconds on a loaded machine, and an interrupted run must be
    gone within 5 s. Exit code 0: the run finished (even if a signal came during the final evaluation);
    128 + the signal's number: a signal stopped it, after its checkpoint (the launcher restarts it,
    ``udwer run --resume`` continues it)."""
    stop = stop_on_signals()
    with zenoh.open(session_config("client", connect=connect, config_file=zenoh_config)) as session:
        bus = ZenohBus(session)
        learner = Learner(cfg, bus, Keys(run_id), Path(run_dir), stop)
        try:
            finished = learner.run()
        finally:
            learner.close()
            bus.close()
    logging.shutdown()
    os._exit(0 if finished else stop.exit_code())
