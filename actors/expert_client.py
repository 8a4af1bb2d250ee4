"""Asking the expert service for a_t^H (eq. 3) as a query on the bus with a timeout."""

from __future__ import annotations

import logging

from protocol.bus import Bus, decoded_replies
from protocol.codec import ProtocolError, encode
from protocol.messages import InterventionReply, InterventionRequest

log = logging.getLogger(__name__)


class ExpertClient:
    def __init__(self, bus: Bus, key: str, timeout_s: float, n_actions: int) -> None:
        self.bus, self.key, self.timeout_s = bus, key, timeout_s
        self.n_actions = n_actions
        self.timeouts = 0
        self.protocol_errors = 0

    def ask(self, request: InterventionRequest) -> InterventionReply | None:
        """The expert's reply, or None if no valid answer came within the timeout (counted as a
        timeout when nothing came at all, as a protocol error when only bad replies did)."""
        answered = False
        for answer in decoded_replies(self.bus.query(self.key, encode(request), self.timeout_s), InterventionReply):
            answered = True
            if isinstance(answer, ProtocolError):
                self.protocol_errors += 1
                log.warning("bad expert reply: %s", answer)
                continue
            if answer.action < self.n_actions:
                return answer
            self.protocol_errors += 1
            log.warning("expert replied with action %d of %d", answer.action, self.n_actions)
        self.timeouts += not answered
        return None
