"""Control transfer of eq. 3: the expert acts iff b ≥ λ."""

from __future__ import annotations

from collections import deque

import numpy as np

from protocol.schedule import linear_schedule


class ControlTransfer:
    """Decides, step by step, whether the expert takes over (eq. 3), within an expert-step budget.

    ``fixed``: λ is the configured threshold (the paper). ``adaptive``: λ is the (1 − r_t) quantile of
    the last ``window`` values of b over all steps (refreshed every 32 steps), with the target
    intervention rate r_t decaying linearly from ``rate_start`` to ``rate_end`` (ThriftyDAgger-style),
    because Q-variance grows with |Q| and a fixed λ drifts as learning proceeds. b keeps growing while
    Q does, so a quantile of past b lags behind; the adaptive mode therefore also holds the expert
    back while its share of the last ``window`` steps is above r_t. Once ``budget`` expert steps are
    used, the agent keeps control.

    With ``agree_window`` > 0 the adaptive target asks less once the agent agrees with the expert:
    r_t is scaled by max(1 − a, 0.1), where a counts the agent's proposals that were the expert's action
    among the last ``agree_window`` expert steps, over ``agree_window`` (:meth:`record_agreement`; steps
    not seen yet count as disagreement, so a few lucky agreements cannot stop the asking). The floor keeps
    the expert asked, so that a is still measured.
    """

    REFRESH_EVERY = 32
    AGREED_FLOOR = 0.1

    def __init__(self, mode: str, threshold: float, rate_start: float, rate_end: float,
                 rate_decay_steps: int, window: int, budget: int, agree_window: int = 0) -> None:
        if mode not in ("fixed", "adaptive"):
            raise ValueError(f"unknown control mode {mode!r}")
        self.mode = mode
        self.threshold = threshold
        self.rate_start, self.rate_end, self.rate_decay_steps = rate_start, rate_end, rate_decay_steps
        self.recent: deque[float] = deque(maxlen=window)
        self.recent_expert: deque[bool] = deque(maxlen=window)
        self.recent_expert_count = 0
        self.budget = budget
        self.used = 0
        self.last_lambda = 0.0
        self._since_refresh = self.REFRESH_EVERY
        self.agreed: deque[bool] = deque(maxlen=max(agree_window, 1))
        self.agree_window = agree_window

    def target_rate(self, t: int) -> float:
        rate = linear_schedule(self.rate_start, self.rate_end, self.rate_decay_steps, t)
        return rate * max(1.0 - self.agreement, self.AGREED_FLOOR) if self.agree_window else rate

    @property
    def agreement(self) -> float:
        """The agent's proposals that were the expert's action, of the last ``agree_window`` expert steps."""
        return sum(self.agreed) / self.agree_window if self.agree_window else 0.0

    def record_agreement(self, agreed: bool) -> None:
        """At an expert step: whether the agent's proposal was the expert's action."""
        self.agreed.append(agreed)

    def current_lambda(self, t: int) -> float:
        if self.mode == "fixed":
            self.last_lambda = self.threshold
        elif (rate := self.target_rate(t)) <= 0.0:
            self.last_lambda = float("inf")
        elif len(self.recent) < 10:
            self.last_lambda = 0.0
        elif self._since_refresh >= self.REFRESH_EVERY:
            self.last_lambda = float(np.quantile(np.fromiter(self.recent, float), 1.0 - rate))
            self._since_refresh = 0
        self._since_refresh += 1
        return self.last_lambda

    def expert_acts(self, b: float, t: int) -> bool:
        """Record b of step t and return True iff the expert should act (b ≥ λ and budget left)."""
        lam = self.current_lambda(t)
        self.recent.append(b)
        if self.used >= self.budget or b < lam:
            return False
        if self.mode == "adaptive" and self.recent_expert_count > self.target_rate(t) * len(self.recent_expert):
            return False
        return True

    @property
    def budget_left(self) -> bool:
        return self.used < self.budget

    def record_step(self, expert: bool) -> None:
        """Who acted in the step just decided (an expert that did not answer counts as the agent)."""
        if len(self.recent_expert) == self.recent_expert.maxlen:
            self.recent_expert_count -= self.recent_expert[0]
        self.recent_expert.append(expert)
        self.recent_expert_count += expert
        self.used += expert
