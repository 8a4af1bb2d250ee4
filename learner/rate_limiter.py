"""Replay-ratio rate limiter (Reverb's SampleToInsertRatio, counted in learner updates).

With ``ratio`` updates per inserted transition after ``warmup`` inserts::

    error = (inserts − warmup) · ratio − updates

The learner may update while ``error > 0``; actors may insert while
``inserts < warmup + updates / ratio + tolerance``, so wall-clock speed of either side cannot change
how many updates each transition gets beyond ``tolerance`` transitions.
"""

from __future__ import annotations


class RateLimiter:
    def __init__(self, ratio: float, warmup: int, tolerance: int) -> None:
        if ratio <= 0 or warmup < 0 or tolerance < 1:
            raise ValueError(f"bad rate limiter ratio={ratio} warmup={warmup} tolerance={tolerance}")
        self.ratio, self.warmup, self.tolerance = ratio, warmup, tolerance

    def updates_due(self, inserts: int, updates: int) -> int:
        """How many updates the learner may run now."""
        if inserts < self.warmup:
            return 0
        return max(0, int((inserts - self.warmup) * self.ratio) - updates)

    def insert_allowance(self, updates: int) -> int:
        """Total inserts the actors may have made, given ``updates`` so far."""
        return self.warmup + int(updates / self.ratio) + self.tolerance
