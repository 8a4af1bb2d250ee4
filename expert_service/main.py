"""Entry point of ``udwer expert``."""

from __future__ import annotations

import logging
import threading
import zlib
from pathlib import Path

import zenoh

from expert_service.backends import Backend, make_expert
from expert_service.dataset import AnswerRecorder
from expert_service.service import ExpertService
from protocol.bus import Bus
from protocol.config import Config
from protocol.keys import Keys
from protocol.transport import ZenohBus, session_config, stop_on_signals

log = logging.getLogger(__name__)


def expert_seed(cfg: Config, expert_id: str) -> int:
    return cfg.actor_seed(1000 + zlib.crc32(expert_id.encode()) % 1000)


def program_expert(cfg: Config, bus: Bus, keys: Keys, expert_id: str, run_dir: Path | None,
                   stop: threading.Event) -> ExpertService:
    """The expert role with a program as the backend (``heuristic``, ``noisy``), on any bus."""
    e = cfg.expert
    backend = make_expert(e.backend, cfg.run.env_id, e.delay_steps, e.wrong_rate, expert_seed(cfg, expert_id))
    return _service(cfg, bus, keys, backend, expert_id, run_dir, stop)


def _service(cfg: Config, bus: Bus, keys: Keys, backend: Backend, expert_id: str, run_dir: Path | None,
             stop: threading.Event) -> ExpertService:
    recorder = AnswerRecorder(run_dir / "expert" / f"{expert_id}.msgpack") if run_dir else None
    stats = run_dir / "expert" / f"{expert_id}.stats.json" if run_dir else None
    service = ExpertService(bus, keys, backend, expert_id, recorder, stop, cfg.transport.metrics_every_s, stats)
    log.info("expert %s (%s) serving %s", expert_id, backend.name, keys.expert_act)
    return service


def main(cfg: Config, run_id: str, connect: list[str], expert_id: str = "0", run_dir: str | None = None,
         zenoh_config: str | None = None) -> int:
    stop = stop_on_signals()
    keys = Keys(run_id)
    out = Path(run_dir) if run_dir else None
    with zenoh.open(session_config("client", connect=connect, config_file=zenoh_config)) as session:
        bus = ZenohBus(session)
        if cfg.expert.backend == "human":
            from expert_service.human import HumanBackend

            backend = HumanBackend(cfg, session, keys, expert_id, expert_seed(cfg, expert_id))
            service = _service(cfg, bus, keys, backend, expert_id, out, stop)
            url = backend.start()
            log.info("operator page for run %s: %s", run_id, url)
            if out:
                (out / "expert" / f"{expert_id}.url").write_text(url + "\n")
        else:
            service = program_expert(cfg, bus, keys, expert_id, out, stop)
        try:
            service.run()
        finally:
            service.close()
            service.backend.close()
            bus.close()
    return stop.exit_code()
