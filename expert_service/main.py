"""Entry point of ``udwer expert``."""

from __future__ import annotations

import json
import logging
import zlib
from pathlib import Path

import zenoh

from expert_service.backends import Backend, make_expert
from expert_service.dataset import AnswerRecorder
from expert_service.service import ExpertService
from protocol.codec import encode
from protocol.config import Config
from protocol.keys import Keys
from protocol.messages import Control, Metrics
from protocol.transport import Inbox, session_config, stop_on_signals

log = logging.getLogger(__name__)


def main(cfg: Config, run_id: str, connect: list[str], expert_id: str = "0", run_dir: str | None = None,
         zenoh_config: str | None = None) -> int:
    stop = stop_on_signals()
    keys = Keys(run_id)
    e = cfg.expert
    seed = cfg.actor_seed(1000 + zlib.crc32(expert_id.encode()) % 1000)
    recorder = AnswerRecorder(Path(run_dir) / "expert" / f"{expert_id}.msgpack") if run_dir else None
    with zenoh.open(session_config("client", connect=connect, config_file=zenoh_config)) as session:
        backend: Backend
        if e.backend == "human":
            from expert_service.human import HumanBackend

            backend = HumanBackend(cfg, session, keys, expert_id, seed)
            url = backend.start()
            log.info("operator page for run %s: %s", run_id, url)
            if run_dir:
                (Path(run_dir) / "expert" / f"{expert_id}.url").write_text(url + "\n")
        else:
            backend = make_expert(e.backend, cfg.run.env_id, e.delay_steps, e.wrong_rate, seed)
        service = ExpertService(session, keys, backend, expert_id, recorder)
        control_inbox = Inbox(Control, lambda msg: stop.set() if msg.command == "shutdown" else None)
        control = session.declare_subscriber(keys.control, control_inbox)
        log.info("expert %s (%s) serving %s", expert_id, backend.name, keys.expert_act)
        values = lambda: {"answers": service.answers, "interventions": service.interventions,
                          "protocol_errors": service.protocol_errors + backend.protocol_errors + control_inbox.errors,
                          **backend.metrics()}
        try:
            while not stop.wait(cfg.transport.metrics_every_s):
                session.put(keys.metrics("expert", expert_id), encode(Metrics(role="expert", id=expert_id,
                                                                              values=values())))
        finally:
            control.undeclare()
            service.close()
            backend.close()
            if run_dir:
                (Path(run_dir) / "expert" / f"{expert_id}.stats.json").write_text(json.dumps(values(), indent=2))
    log.info("expert %s answered %d requests", expert_id, service.answers)
    return stop.exit_code()
