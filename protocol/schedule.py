"""The linear schedules the config describes (exploration, target rates, learning rate, PER's beta)."""

from __future__ import annotations


def linear_schedule(start: float, end: float, steps: int, t: float) -> float:
    """``start`` falling (or rising) linearly to ``end`` over ``steps``, then ``end`` (steps ≤ 0: ``end``)."""
    if steps <= 0 or t >= steps:
        return end
    return start + (end - start) * t / steps
