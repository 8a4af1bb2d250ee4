"""Long-lived threads and bus handlers of a role that cannot die silently.

A role's own threads (the operator state publisher, the operator page's server, the learner's checkpoint
writer) run their target through :func:`guarded_thread`, and every handler a role gives its bus
(a subscriber, a queryable, a liveliness watcher: on Zenoh they run on Zenoh's own threads) runs through
:func:`guarded` (``protocol/transport.py``, ``protocol/memory_bus.py``). An exception that escapes is
logged with its traceback, counted in :data:`DEATHS`, and fails the role. By default the process then exits at
once with :data:`THREAD_DIED_EXIT`, as a crash would: every role is built to survive ``kill -9`` (the
learner rebuilds from its checkpoint and log, actors resend from their journal), the launcher restarts
any role that exits non-zero and counts these exits as ``thread_deaths`` in the run's summary. A role
that half-works with a dead thread (the operator page showing a frozen state while the actors think no
person is there, an expert whose backend raises leaving every query unanswered) is worse than a
restarted one. On the in-memory bus the whole job is one process: there a death fails the simulated
run instead, named and counted the same way (:class:`~protocol.memory_bus.MemoryNetwork`).
"""

from __future__ import annotations

import logging
import os
import threading
from collections import Counter
from collections.abc import Callable
from typing import Any, TypeVar

log = logging.getLogger(__name__)

THREAD_DIED_EXIT = 70
"""A role's exit code when one of its guarded threads or bus handlers died (sysexits' EX_SOFTWARE)."""
DEATHS: Counter[str] = Counter()
"""Deaths of guarded threads and bus handlers in this process, by name (a thread's, a handler's key)."""

OnDeath = Callable[[str], None]
R = TypeVar("R")


def exit_role(reason: str) -> None:
    """The default reaction to a death: end the process with :data:`THREAD_DIED_EXIT`."""
    log.critical("the role fails: %s", reason)
    logging.shutdown()
    os._exit(THREAD_DIED_EXIT)


def guarded(name: str, call: Callable[..., R], on_death: OnDeath, kind: str = "thread",
            passes: tuple[type[BaseException], ...] = ()) -> Callable[..., R | None]:
    """``call`` as a part of the role that cannot die silently: an exception escaping it (other than
    ``passes``, which go on to the caller) is logged, counted under ``name`` and ``on_death`` gets a
    one-line reason ("<kind> <name> died: ..."); the wrapper then returns None."""

    def run(*args: Any) -> R | None:
        try:
            return call(*args)
        except passes:
            raise
        except BaseException as exc:
            DEATHS[name] += 1
            log.critical("%s %s died", kind, name, exc_info=exc)
            on_death(f"{kind} {name} died: {type(exc).__name__}: {exc}")
            return None

    return run


def guarded_thread(name: str, target: Callable[[], None], on_death: OnDeath = exit_role) -> threading.Thread:
    """A daemon thread running ``target`` :func:`guarded`; a target that returns ends the thread normally."""
    return threading.Thread(target=guarded(name, target, on_death), name=name, daemon=True)
