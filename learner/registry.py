"""Building a replay part (weighting or sampler) by the name a method gives it (``protocol.methods``)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

from protocol.config import Config, Section

Part = TypeVar("Part")
Factory = Callable[[Any, int], Part]
"""A registered part's constructor: (its config section, or None when it reads none; the replay's capacity)."""


def build(kind: str, registry: dict[str, Factory[Part]], sections: dict[str, str | None], name: str,
          cfg: Config) -> Part:
    """The ``kind`` registered as ``name``, made from the config section ``sections`` names for it and
    ``learner.buffer_size``; ValueError naming the known ones for a name not registered."""
    if name not in registry:
        raise ValueError(f"no {kind} {name!r} (known: {', '.join(registry)})")
    attr = sections[name]
    section: Section | None = getattr(cfg, attr) if attr else None
    return registry[name](section, cfg.learner.buffer_size)
