"""The learner's measured trust in its expert: a running share of expert rows that pass the Q-filter."""

from __future__ import annotations


class ExpertTrust:
    """T, an exponential moving average over updates of f_k, the share of update k's expert rows whose
    action the critic does not rate below its own best by more than the tolerance (the Q-filter,
    :class:`learner.ddqn.DDQN`): T ← T + (f_k − T)/H, H = ``horizon`` updates, T = 1 before any evidence.
    ``passed`` and ``rows`` count the filter's verdicts over the whole run."""

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon
        self.value = 1.0
        self.passed = 0
        self.rows = 0

    def observe(self, passed: int, rows: int) -> None:
        """One update's verdicts: ``passed`` of its ``rows`` expert rows passed (no expert row: no evidence)."""
        if rows:
            self.passed += passed
            self.rows += rows
            self.value += (passed / rows - self.value) / self.horizon

    def figures(self) -> dict[str, float | int | None]:
        """T now, and the share of every verdict of the run that passed (None before any)."""
        return {"value": self.value, "passed": self.passed, "rows": self.rows,
                "pass_share": self.passed / self.rows if self.rows else None}
