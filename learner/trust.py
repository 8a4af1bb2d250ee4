"""The learner's measured trust in its expert: a running share of expert rows that pass the Q-filter,
and whether the filter is on (from the start, or since the trust fell below a floor)."""

from __future__ import annotations


class ExpertTrust:
    """T, an exponential moving average over updates of f_k, the share of update k's expert rows whose
    action the critic does not rate below its own best by more than the tolerance (the Q-filter,
    :class:`learner.ddqn.DDQN`): T ← T + (f_k − T)/H, H = ``horizon`` updates, T = 1 before any evidence.
    ``passed`` and ``rows`` count the filter's verdicts over the whole run; ``lowest`` is the least T
    reached, the margin a floor (``engage_below``) would have had.

    ``filtering``: the filter is on (``imitation.q_filter``), or was switched on for the rest of the run
    at update ``engaged_at`` when T fell below ``engage_below`` (``imitation.filter_below``; 0: never)."""

    def __init__(self, horizon: int, filtering: bool = False, engage_below: float = 0.0) -> None:
        self.horizon = horizon
        self.engage_below = engage_below
        self.value = 1.0
        self.lowest = 1.0
        self.passed = 0
        self.rows = 0
        self.filtering = filtering
        self.engaged_at: int | None = 0 if filtering else None

    def observe(self, passed: int, rows: int, update: int) -> bool:
        """Update ``update``'s verdicts: ``passed`` of its ``rows`` expert rows passed (no expert row: no
        evidence). True if the filter switched on with them."""
        if not rows:
            return False
        self.passed += passed
        self.rows += rows
        self.value += (passed / rows - self.value) / self.horizon
        self.lowest = min(self.lowest, self.value)
        if self.filtering or self.value >= self.engage_below:
            return False
        self.filtering, self.engaged_at = True, update
        return True

    def figures(self) -> dict[str, float | int | bool | None]:
        """T now and its lowest of the run, the share of every verdict of the run that passed (None before
        any), whether the filter is on and the update it came on at (0: from the start; None: never)."""
        return {"value": self.value, "lowest": self.lowest, "passed": self.passed, "rows": self.rows,
                "pass_share": self.passed / self.rows if self.rows else None,
                "q_filter": self.filtering, "filter_since_update": self.engaged_at}
