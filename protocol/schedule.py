"""The linear schedules the config describes (exploration, target rates, learning rate, PER's beta)."""

from __future__ import annotations


def linear_schedule(start: float, end: float, steps: int, t: float) -> float:
    """``start`` falling (or rising) linearly to ``end`` over ``steps``, then ``end`` (steps ≤ 0: ``end``)."""
    if steps <= 0 or t >= steps:
        return end
    return start + (end - start) * t / steps


def optional_decay(start: float, end: float, steps: int, t: float) -> float:
    """As :func:`linear_schedule`, but ``steps`` = 0 means no decay: ``start`` throughout (a config's
    "decay over this many updates, 0: constant")."""
    return linear_schedule(start, end, steps, t) if steps else start
