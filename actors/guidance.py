"""Who acts at one actor step when the expert may be a person: the actor side of the operator contract.

Transport-free: ``ask`` sends one InterventionRequest and returns the reply (None on timeout), ``clock``
and ``sleep`` are time.monotonic and time.sleep in an actor, and fakes in tests.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

import numpy as np

from protocol.messages import InterventionReply, InterventionRequest
from protocol.operator import OperatorState

log = logging.getLogger(__name__)

WAIT_POLL_S = 0.02
"""How long the actor sleeps between asks while its request is queued for a person."""
MAX_WAIT_S = 60.0
"""The actor's own limit on a queued request, in case a backend never ends its wait (it should, with a
fallback answer after its offer timeout)."""

Ask = Callable[[InterventionRequest], "InterventionReply | None"]


class Guidance:
    """Eq. 3's control transfer extended to a person: ask when the agent wants the expert, while the
    expert holds control, or while the operator claims this actor; wait while queued; pace held steps.

    A reply with ``hold`` makes the next step ask with ``held=True`` whatever b is; ``pace_hz`` spaces
    consecutive held steps at least 1/pace_hz apart (the actor never waits on the browser, only on its
    own clock). A missing reply, or ``intervene=False``, leaves the step to the agent.
    """

    def __init__(self, ask: Ask, clock: Callable[[], float], sleep: Callable[[float], None], actor_id: int) -> None:
        self.ask, self.clock, self.sleep, self.actor_id = ask, clock, sleep, actor_id
        self.held = False
        self.claimed = False
        self.pace_hz = 0.0
        self.last_held_step = -np.inf
        self.waits = 0

    def on_operator_state(self, state: OperatorState) -> None:
        """Called on every OperatorState (any thread): a claim on this actor makes it ask every step."""
        self.claimed = state.claim == self.actor_id

    @property
    def holding(self) -> bool:
        """The expert keeps control (or the operator claims this actor): the next step asks whatever b is."""
        return self.held or self.claimed

    def decide(self, request: InterventionRequest, wants_expert: bool) -> InterventionReply | None:
        """The reply whose expert acts this step, or None when the agent does. ``wants_expert`` is eq. 3's
        verdict (b ≥ λ and budget left, or a watching expert); ``request`` says ``held=False``."""
        held = self.holding
        if not (wants_expert or held):
            return None
        if held and self.pace_hz > 0:
            delay = self.last_held_step + 1.0 / self.pace_hz - self.clock()
            if delay > 0:
                self.sleep(delay)
        asked = self.clock()
        reply = self._ask(dataclasses.replace(request, held=held))
        self.held = reply is not None and reply.intervene and reply.hold
        if reply is not None and self.held:
            self.pace_hz = reply.pace_hz
            self.last_held_step = asked if held else self.clock()
        return reply if reply is not None and reply.intervene else None

    def _ask(self, request: InterventionRequest) -> InterventionReply | None:
        deadline = self.clock() + MAX_WAIT_S
        while True:
            reply = self.ask(request)
            if reply is None or not reply.wait:
                return reply
            if self.clock() >= deadline:
                log.warning("actor %d: request still queued after %.0f s; the agent acts", self.actor_id, MAX_WAIT_S)
                return None
            self.waits += 1
            self.sleep(WAIT_POLL_S)
