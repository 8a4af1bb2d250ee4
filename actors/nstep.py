"""n-step returns, formed where the true step order is known: in the actor."""

from __future__ import annotations

from collections import deque
from typing import Any, NamedTuple

import numpy as np


class Transition(NamedTuple):
    """One row of a TransitionChunk, in its column order."""

    obs: np.ndarray
    action: int
    reward: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool
    discount: float
    b: float
    human: bool
    agent_action: int
    policy_version: int
    episode: int


class NStepReturns:
    """Turns one actor's step stream into transitions (s_t, a_t, R_t^(k), s_{t+k}, γ^k, ...).

    R_t^(k) = Σ_{i<k} γ^i r_{t+i} with k = n, or fewer at an episode's end (terminated: no bootstrap;
    truncated: bootstrap from the last state). ``extra`` rides along with s_t: (b, human, agent_action,
    policy_version, episode) of step t. Every env step yields exactly one transition.
    """

    def __init__(self, n: int, gamma: float) -> None:
        if n < 1:
            raise ValueError(f"n-step must be >= 1, got {n}")
        self.n, self.gamma = n, gamma
        self.pending: deque[tuple[Any, int, float, tuple]] = deque()

    def step(self, obs, action: int, reward: float, next_obs, terminated: bool, truncated: bool,
             extra: tuple) -> list[Transition]:
        self.pending.append((obs, action, reward, extra))
        if terminated or truncated:
            return self.flush(next_obs, terminated, truncated)
        if len(self.pending) == self.n:
            return [self._pop(next_obs, False, False)]
        return []

    def flush(self, next_obs, terminated: bool = False, truncated: bool = False) -> list[Transition]:
        """Emit every pending step (episode end, or the actor stopping mid-episode)."""
        out = []
        while self.pending:
            out.append(self._pop(next_obs, terminated, truncated))
        return out

    def _pop(self, next_obs, terminated: bool, truncated: bool) -> Transition:
        ret = 0.0
        for i, (_, _, reward, _) in enumerate(self.pending):
            ret += self.gamma**i * reward
        discount = self.gamma ** len(self.pending)
        obs, action, _, extra = self.pending.popleft()
        return Transition(obs, action, ret, next_obs, terminated, truncated, discount, *extra)
