"""How many intra-op threads the learner's torch takes, decided from the machine and the run."""

from __future__ import annotations

import os

ACTOR_CORE_SHARE = 0.25
SERVICES_CORE_SHARE = 0.25
AUTO_MAX_THREADS = 2


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports one, else the CPU count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def learner_threads(requested: int, actors: int, cores: int | None = None) -> tuple[int, str]:
    """(threads, why): ``requested`` if > 0; else 2 when the local actors and services leave at least
    half a core idle beside the learner's own, 1 otherwise.

    The rate limiter ties the actors' combined pace to the learner's, so an actor process uses well
    under a core (≈ 10 % of one at 300 updates/s); each is counted as ``ACTOR_CORE_SHARE`` and the
    router, expert and evaluator together as ``SERVICES_CORE_SHARE``. A second thread speeds the
    update's matmuls only while a core is free for it, and more than two gain little at these shapes.
    Actors on other hosts are counted as local: the choice errs towards one thread.
    """
    cores = usable_cores() if cores is None else cores
    if requested > 0:
        return requested, f"learner.threads = {requested}"
    idle = cores - 1 - actors * ACTOR_CORE_SHARE - SERVICES_CORE_SHARE
    threads = max(1, min(AUTO_MAX_THREADS, 1 + int(idle >= 0.5)))
    return threads, f"auto: {cores} usable cores, {actors} actor(s) leave {max(idle, 0.0):.2f} idle"
