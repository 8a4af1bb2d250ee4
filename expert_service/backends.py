"""Expert backends: who decides a_t^H for a state."""

from __future__ import annotations

from collections import deque
from typing import NamedTuple, Protocol

import numpy as np

from expert_service.lunar_lander import heuristic_pilot, in_danger
from protocol.messages import InterventionReply, InterventionRequest


class Answer(NamedTuple):
    """A backend's answer to one request (InterventionReply without the expert id).

    ``latency_s``: from the actor's first ask for this step to this answer (a person's wait)."""

    action: int
    intervene: bool
    source: str
    hold: bool = False
    pace_hz: float = 0.0
    wait: bool = False
    latency_s: float = 0.0

    def reply(self, expert_id: str) -> InterventionReply:
        """The wire reply that carries this answer."""
        return InterventionReply(action=self.action, intervene=self.intervene, expert_id=expert_id,
                                 source=self.source, hold=self.hold, pace_hz=self.pace_hz, wait=self.wait)


class Backend(Protocol):
    name: str

    def answer(self, request: InterventionRequest) -> Answer:
        """The answer to one request; called on Zenoh's threads, so it must not block."""

    def metrics(self) -> dict[str, float]:
        """The backend's own counters for the expert's Metrics."""

    @property
    def protocol_errors(self) -> int:
        """Bad messages the backend itself received (a program receives none)."""

    def close(self) -> None: ...


class Expert(Protocol):
    name: str
    """Who this expert is, one of ``protocol.messages.SOURCES``: the provenance of its actions."""

    def act(self, request: InterventionRequest) -> int:
        """The expert's action for the request's state."""


class ProgramExpert:
    """A program that answers at once: its action, taken over as :func:`takes_over` decides."""

    name: str

    def act(self, request: InterventionRequest) -> int:
        raise NotImplementedError

    def answer(self, request: InterventionRequest) -> Answer:
        action = self.act(request)
        return Answer(action=action, intervene=takes_over(request, action), source=self.name)

    def metrics(self) -> dict[str, float]:
        return {}

    @property
    def protocol_errors(self) -> int:
        return 0

    def close(self) -> None:
        """Nothing to release."""


class HeuristicExpert(ProgramExpert):
    """gymnasium's hand-written LunarLander controller (discrete version), a near-optimal pilot."""

    name = "heuristic"

    def __init__(self, env_id: str) -> None:
        self._pilot = heuristic_pilot(env_id)

    def act(self, request: InterventionRequest) -> int:
        return self._pilot(request.obs)


class NoisyExpert(ProgramExpert):
    """An imperfect human around another expert.

    Reaction delay: the answer is the inner expert's action for the oldest state this expert was
    shown within the last ``delay_steps`` steps of the same actor's episode (the human is still
    reacting to what they saw then). Slips: with probability
    ``wrong_rate`` the answer is a uniformly chosen *different* action.
    """

    def __init__(self, inner: Expert, delay_steps: int, wrong_rate: float, seed: int) -> None:
        self.inner = inner
        self.name = "noisy"
        self.delay_steps = delay_steps
        self.wrong_rate = wrong_rate
        self.rng = np.random.default_rng(seed)
        self.history: dict[int, tuple[int, deque]] = {}

    def act(self, request: InterventionRequest) -> int:
        episode, states = self.history.get(request.actor_id, (-1, deque()))
        if episode != request.episode:
            states = deque(maxlen=self.delay_steps + 1)
            self.history[request.actor_id] = (request.episode, states)
        while states and states[0][0] < request.step - self.delay_steps:
            states.popleft()
        states.append((request.step, request))
        target = request.step - self.delay_steps
        delayed = next((r for step, r in states if step >= target), request)
        action = self.inner.act(delayed)
        if request.n_actions > 1 and self.rng.random() < self.wrong_rate:
            action = int((action + self.rng.integers(1, request.n_actions)) % request.n_actions)
        return action


def takes_over(request: InterventionRequest, expert_action: int) -> bool:
    """Whether the expert acts for this request.

    A takeover request (b ≥ λ, eq. 3) always gets the expert's action. A watch request (PHIL) gets it
    only when the expert disagrees with the agent's proposed action in a state it judges risky.
    """
    if request.kind == "takeover":
        return True
    return expert_action != request.agent_action and in_danger(request.obs)


def make_expert(backend: str, env_id: str, delay_steps: int, wrong_rate: float, seed: int) -> ProgramExpert:
    if backend == "heuristic":
        return HeuristicExpert(env_id)
    if backend == "noisy":
        return NoisyExpert(HeuristicExpert(env_id), delay_steps, wrong_rate, seed)
    raise ValueError(f"unknown expert backend {backend!r}")
