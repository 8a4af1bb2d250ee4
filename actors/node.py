"""The Zenoh side shared by the training and the evaluation actor: subscriptions and weight fetch."""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from typing import Any

import zenoh

from actors.inbound import Inbound
from protocol.codec import ProtocolError
from protocol.keys import Keys
from protocol.messages import Control, Credits, PolicyWeights
from protocol.transport import Inbox, decoded_replies, wait_alive

log = logging.getLogger(__name__)


class ActorNode:
    """Subscribes an actor process to weights and control (once, whatever its lanes) and to each
    logical actor's credits; announces each logical actor's liveliness (the evaluator's, with no
    ``actor_ids``); counts protocol errors."""

    def __init__(self, session: zenoh.Session, keys: Keys, role: str, actor_ids: Sequence[int] = ()) -> None:
        self.session = session
        self.keys = keys
        self.inbound = Inbound(actor_ids)
        self.inboxes: list[Inbox[Any]]
        self.inboxes = [
            Inbox(PolicyWeights, self.inbound.on_weights),
            Inbox(Control, self.inbound.on_control),
        ]
        self.entities: list[zenoh.Subscriber[None] | zenoh.LivelinessToken]
        self.entities = [
            session.declare_subscriber(keys.weights, self.inboxes[0]),
            session.declare_subscriber(keys.control, self.inboxes[1]),
        ]
        for actor_id in actor_ids:
            self.inboxes.append(Inbox(Credits, self.inbound.on_credits))
            self.entities.append(session.declare_subscriber(keys.credits(actor_id), self.inboxes[-1]))
        idents: Sequence[int | str] = actor_ids or ["eval"]
        for ident in idents:
            self.entities.append(session.liveliness().declare_token(keys.alive(role, ident)))
        self.fetch_errors = 0

    @property
    def protocol_errors(self) -> int:
        return self.fetch_errors + sum(i.errors for i in self.inboxes)

    def fetch_latest_weights(self, timeout: float, stop: threading.Event, ended: threading.Event) -> PolicyWeights | None:
        """Wait for the learner, then ask its ``weights/latest`` queryable (a late joiner's first weights)
        until they come, ``stop`` is set (a signal) or ``ended`` (the run is over for this process: any
        control command for a training actor, only ``shutdown`` for the evaluator, which still has the final
        evaluation to play)."""
        if not wait_alive(self.session, self.keys.alive("learner", 0), timeout=timeout, stop=stop):
            return None
        while not stop.is_set() and not ended.is_set():
            for weights in decoded_replies(self.session.get(self.keys.weights_latest, timeout=2.0), PolicyWeights):
                if isinstance(weights, ProtocolError):
                    self.fetch_errors += 1
                    log.warning("bad weights reply: %s", weights)
                else:
                    self.inbound.on_weights(weights)
            latest = self.inbound.wait_weights(timeout=0.5)
            if latest is not None:
                return latest
        return None

    def close(self) -> None:
        for entity in reversed(self.entities):
            entity.undeclare()
        self.entities = []
