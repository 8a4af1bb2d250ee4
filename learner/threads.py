"""How many intra-op threads the learner's torch takes, decided from the machine and the run."""

from __future__ import annotations

import os

ACTOR_CORE_SHARE = 0.25
SERVICES_CORE_SHARE = 0.25
AUTO_MAX_THREADS = 2


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports one, else the CPU count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def busy_cores() -> float:
    """Work already on the machine: the 1-minute load average (0 where the OS has none)."""
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0


def learner_threads(requested: int, actors: int, cores: int | None = None,
                    busy: float | None = None) -> tuple[int, str]:
    """(threads, why): ``requested`` if > 0; else 2 when a whole core is left idle beside the learner's
    own by the local actors, the services and the work already running, 1 otherwise.

    The rate limiter ties the actors' combined pace to the learner's, so an actor process uses well
    under a core (≈ 10 % of one at 300 updates/s); each logical actor (``actors``: every env of every
    actor process) is counted as ``ACTOR_CORE_SHARE``, which errs towards one thread, and the
    router, expert and evaluator together as ``SERVICES_CORE_SHARE``. A whole core, because the
    stakes are lopsided: on a free core the second thread gained 17-47 %, but with the other core
    busy the update's parallel regions wait for a descheduled thread and the learner fell from
    ≈ 300 to ≈ 20 updates/s. Actors on other hosts are counted as local: the choice errs towards one.
    """
    if requested > 0:
        return requested, f"learner.threads = {requested}"
    cores = usable_cores() if cores is None else cores
    busy = busy_cores() if busy is None else busy
    idle = cores - 1 - actors * ACTOR_CORE_SHARE - SERVICES_CORE_SHARE - busy
    threads = min(AUTO_MAX_THREADS, 1 + int(idle >= 1.0))
    return threads, (f"auto: {cores} usable cores, load {busy:.2f}, {actors} actor(s): "
                     f"{max(idle, 0.0):.2f} cores idle beside the learner's")
