"""``udwer router``: a Zenoh router in a Python session, serving until SIGINT/SIGTERM."""

from __future__ import annotations

import logging

import zenoh

from protocol.transport import session_config, stop_on_signals

log = logging.getLogger(__name__)


def main(listen: list[str], connect: list[str] | tuple[str, ...] = (), zenoh_config: str | None = None) -> int:
    stop = stop_on_signals()
    with zenoh.open(session_config("router", connect=connect, listen=listen, config_file=zenoh_config)):
        log.info("zenoh router listening on %s", ", ".join(listen) or "its config's endpoints")
        stop.wait()
    return 0
