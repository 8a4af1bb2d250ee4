"""Plain snapshots of an object's attributes, for the learner's checkpointed state."""

from __future__ import annotations

import copy
from typing import Any


def object_state(obj: Any) -> dict:
    """A deep copy of an object's attributes (numpy arrays, numbers, nested plain objects)."""
    return {k: object_state(v) if hasattr(v, "__dict__") else copy.deepcopy(v) for k, v in vars(obj).items()}


def load_object_state(obj: Any, state: dict) -> None:
    """Set ``obj``'s attributes from a snapshot of :func:`object_state`. ValueError for an attribute the
    object does not have (a checkpoint of another version of the code), so none is loaded silently
    beside the one the code reads."""
    unknown = sorted(set(state) - set(vars(obj)))
    if unknown:
        raise ValueError(f"a {type(obj).__name__} has no {', '.join(unknown)} (a snapshot of another version of it?)")
    for key, value in state.items():
        if isinstance(value, dict) and hasattr(getattr(obj, key, None), "__dict__"):
            load_object_state(getattr(obj, key), value)
        else:
            setattr(obj, key, copy.deepcopy(value))
