"""n-step returns, formed where the true step order is known: in the actor."""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from protocol.messages import Transition


class NStepReturns:
    """Turns one actor's step stream into transitions (s_t, a_t, R_t^(k), s_{t+k}, γ^k, ...).

    R_t^(k) = Σ_{i<k} γ^i r_{t+i} with k = n, or fewer at an episode's end (terminated: no bootstrap;
    truncated: bootstrap from the last state). ``tags`` ride along with s_t: the transition's other
    columns (b, source, agent_action, policy_version, episode of step t). Every env step yields exactly
    one transition.
    """

    def __init__(self, n: int, gamma: float) -> None:
        if n < 1:
            raise ValueError(f"n-step must be >= 1, got {n}")
        self.n, self.gamma = n, gamma
        self.pending: deque[tuple[Any, int, float, dict]] = deque()

    def step(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray, terminated: bool, truncated: bool,
             tags: dict) -> list[Transition]:
        self.pending.append((obs, action, reward, tags))
        if terminated or truncated:
            return self.flush(next_obs, terminated, truncated)
        if len(self.pending) == self.n:
            return [self._pop(next_obs, False, False)]
        return []

    def flush(self, next_obs: np.ndarray, terminated: bool = False, truncated: bool = False) -> list[Transition]:
        """Emit every pending step (episode end, or the actor stopping mid-episode)."""
        out = []
        while self.pending:
            out.append(self._pop(next_obs, terminated, truncated))
        return out

    def _pop(self, next_obs: np.ndarray, terminated: bool, truncated: bool) -> Transition:
        ret = 0.0
        for i, (_, _, reward, _) in enumerate(self.pending):
            ret += self.gamma**i * reward
        obs, action, _, tags = self.pending.popleft()
        return Transition(obs=obs, action=action, reward=ret, next_obs=next_obs, terminated=terminated,
                          truncated=truncated, discount=self.gamma ** (len(self.pending) + 1), **tags)
