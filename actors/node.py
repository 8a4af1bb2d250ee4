"""The bus side shared by the training and the evaluation actor: subscriptions and the first weights."""

from __future__ import annotations

import logging
from collections.abc import Sequence

from actors.inbound import Inbound
from protocol.bus import Bus, Inbox, decoded_replies
from protocol.codec import ProtocolError
from protocol.keys import Keys
from protocol.messages import Control, Credits, PolicyWeights

log = logging.getLogger(__name__)

WEIGHTS_QUERY_S = 2.0


class ActorNode:
    """Subscribes an actor process to weights and control (once, whatever its lanes) and to each
    logical actor's credits; announces each logical actor's liveliness (the evaluator's, with no
    ``actor_ids``); counts protocol errors."""

    def __init__(self, bus: Bus, keys: Keys, role: str, actor_ids: Sequence[int] = ()) -> None:
        self.bus = bus
        self.keys = keys
        self.inbound = Inbound(actor_ids)
        self.inboxes: list[Inbox] = [Inbox(PolicyWeights, self.inbound.on_weights), Inbox(Control, self.inbound.on_control)]
        self.handles = [bus.subscribe(keys.weights, self.inboxes[0].on), bus.subscribe(keys.control, self.inboxes[1].on)]
        for actor_id in actor_ids:
            self.inboxes.append(Inbox(Credits, self.inbound.on_credits))
            self.handles.append(bus.subscribe(keys.credits(actor_id), self.inboxes[-1].on))
        idents: Sequence[int | str] = actor_ids or ["eval"]
        for ident in idents:
            self.handles.append(bus.announce(keys.alive(role, ident)))
        self.fetch_errors = 0

    @property
    def protocol_errors(self) -> int:
        return self.fetch_errors + sum(i.errors for i in self.inboxes)

    def learner_alive(self) -> bool:
        return self.bus.alive(self.keys.alive("learner", 0)) > 0

    def fetch_latest_weights(self) -> PolicyWeights | None:
        """A late joiner's first weights: once the learner is known, ask its ``weights/latest`` queryable
        (a query sent before the queryable is known gets no reply). None: not yet, ask again later."""
        weights = self.inbound.take_weights(-1)
        if weights is not None or not self.learner_alive():
            return weights
        for reply in decoded_replies(self.bus.query(self.keys.weights_latest, b"", WEIGHTS_QUERY_S), PolicyWeights):
            if isinstance(reply, ProtocolError):
                self.fetch_errors += 1
                log.warning("bad weights reply: %s", reply)
            else:
                self.inbound.on_weights(reply)
        return self.inbound.take_weights(-1)

    def close(self) -> None:
        for handle in reversed(self.handles):
            handle.close()
        self.handles = []
