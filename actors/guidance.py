"""Who acts at one actor step when the expert may be a person: the actor side of the operator contract.

Transport-free: ``ask`` sends one InterventionRequest and returns the reply (None on timeout), ``clock``
and ``sleep`` are time.monotonic and time.sleep in an actor, and fakes in tests.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from protocol.messages import InterventionReply
from protocol.operator import OperatorState

log = logging.getLogger(__name__)

WAIT_POLL_S = 0.02
"""How long the actor sleeps between asks while its request is queued for a person."""
MAX_WAIT_S = 60.0
"""The actor's own limit on a queued request, in case a backend never ends its wait (it should, with a
fallback answer after its offer timeout)."""

Ask = Callable[..., InterventionReply | None]
"""``ask(episode=, step=, obs=, agent_action=, b=, lam=, held=)``: ExpertClient.ask with the actor id bound."""


class Decision(NamedTuple):
    """The step's action; ``source`` is who chose it (protocol.messages.SOURCES); ``held``: the actor asked
    because the expert kept control or the operator claimed it, not because of eq. 3."""

    action: int
    source: str
    held: bool


class Guidance:
    """Eq. 3's control transfer extended to a person: ask when the agent wants the expert, while the
    expert holds control, or while the operator claims this actor; wait while queued; pace held steps.

    A reply with ``hold`` makes the next step ask with ``held=True`` whatever b is; ``pace_hz`` spaces
    consecutive held steps at least 1/pace_hz apart (the actor never waits on the browser, only on its
    own clock). A missing or invalid reply, or ``intervene=False``, leaves the agent's action.
    """

    def __init__(self, ask: Ask, clock: Callable[[], float], sleep: Callable[[float], None], n_actions: int,
                 *, actor_id: int) -> None:
        self.ask, self.clock, self.sleep, self.n_actions, self.actor_id = ask, clock, sleep, n_actions, actor_id
        self.held = False
        self.claimed = False
        self.pace_hz = 0.0
        self.last_held_step = -np.inf
        self.waits = 0

    def on_operator_state(self, state: OperatorState) -> None:
        """Called on every OperatorState (any thread): a claim on this actor makes it ask every step."""
        self.claimed = state.claim == self.actor_id

    def decide(self, obs: np.ndarray, b: float, lam: float, wants_expert: bool, agent_action: int,
               episode: int, step: int) -> Decision:
        """The action of one step. ``wants_expert`` is eq. 3's verdict (b ≥ λ and budget left)."""
        held = self.held or self.claimed
        if not (wants_expert or held):
            return Decision(agent_action, "agent", False)
        if held and self.pace_hz > 0:
            delay = self.last_held_step + 1.0 / self.pace_hz - self.clock()
            if delay > 0:
                self.sleep(delay)
        asked = self.clock()
        reply = self._ask(obs, b, lam, agent_action, episode, step, held)
        self.held = reply is not None and reply.intervene and reply.hold
        if self.held:
            self.pace_hz = reply.pace_hz
            self.last_held_step = asked if held else self.clock()
        if reply is None or not reply.intervene:
            return Decision(agent_action, "agent", held)
        return Decision(reply.action, reply.source, held)

    def _ask(self, obs: np.ndarray, b: float, lam: float, agent_action: int, episode: int, step: int,
             held: bool) -> InterventionReply | None:
        deadline = self.clock() + MAX_WAIT_S
        while True:
            reply = self.ask(episode=episode, step=step, obs=obs, agent_action=agent_action, b=b, lam=lam, held=held)
            if reply is None or not reply.wait:
                break
            if self.clock() >= deadline:
                log.warning("actor %d: request still queued after %.0f s; the agent acts", self.actor_id, MAX_WAIT_S)
                return None
            self.waits += 1
            self.sleep(WAIT_POLL_S)
        if reply is not None and reply.action >= self.n_actions:
            log.warning("actor %d: expert action %d of %d actions", self.actor_id, reply.action, self.n_actions)
            return None
        return reply
