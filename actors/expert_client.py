"""Asking the expert service for a_t^H (eq. 3) as a Zenoh query with a timeout."""

from __future__ import annotations

import logging

import numpy as np
import zenoh

from protocol.codec import ProtocolError, decode, encode
from protocol.messages import InterventionReply, InterventionRequest, wire_lambda

log = logging.getLogger(__name__)


class ExpertClient:
    def __init__(self, session: zenoh.Session, key: str, timeout_s: float, n_actions: int) -> None:
        self.querier = session.declare_querier(key, timeout=timeout_s)
        self.n_actions = n_actions
        self.timeouts = 0
        self.protocol_errors = 0

    def ask(self, actor_id: int, episode: int, step: int, obs: np.ndarray, agent_action: int, b: float,
            kind: str = "takeover", lam: float = 0.0, held: bool = False) -> InterventionReply | None:
        """The expert's reply, or None if no valid answer came within the timeout (counted as a
        timeout when nothing came at all, as a protocol error when only bad replies did).

        ``lam`` is the λ in force (infinite is sent as LAMBDA_NEVER); ``held``: asked because the
        expert kept control or the operator claimed this actor (see InterventionRequest)."""
        request = InterventionRequest(actor_id=actor_id, episode=episode, step=step,
                                      obs=np.asarray(obs, np.float32), agent_action=int(agent_action),
                                      b=float(b), lam=wire_lambda(lam), held=bool(held),
                                      n_actions=self.n_actions, kind=kind)
        answered = False
        for reply in self.querier.get(payload=encode(request)):
            if reply.ok is None:
                continue
            answered = True
            try:
                answer = decode(reply.ok.payload.to_bytes(), InterventionReply)
            except ProtocolError as exc:
                self.protocol_errors += 1
                log.warning("bad expert reply: %s", exc)
                continue
            if answer.action < self.n_actions:
                return answer
            self.protocol_errors += 1
            log.warning("expert replied with action %d of %d", answer.action, self.n_actions)
        self.timeouts += not answered
        return None

    def close(self) -> None:
        self.querier.undeclare()
