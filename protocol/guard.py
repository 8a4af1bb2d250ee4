"""Long-lived threads of a role that cannot die silently.

A role's own threads (the operator state publisher, the operator page's server, the learner's checkpoint
writer) run their target through :func:`guarded_thread`: an exception that escapes the target is logged
with its traceback, counted in :data:`DEATHS`, and fails the role. By default the process then exits at
once with :data:`THREAD_DIED_EXIT`, as a crash would: every role is built to survive ``kill -9`` (the
learner rebuilds from its checkpoint and log, actors resend from their journal), the launcher restarts
any role that exits non-zero and counts these exits as ``thread_deaths`` in the run's summary. A role
that half-works with a dead thread (the operator page showing a frozen state while the actors think no
person is there) is worse than a restarted one.
"""

from __future__ import annotations

import logging
import os
import threading
from collections import Counter
from collections.abc import Callable

log = logging.getLogger(__name__)

THREAD_DIED_EXIT = 70
"""A role's exit code when one of its guarded threads died (sysexits' EX_SOFTWARE)."""
DEATHS: Counter[str] = Counter()
"""Deaths of guarded threads in this process, by thread name."""

OnDeath = Callable[[str], None]


def exit_role(reason: str) -> None:
    """The default reaction to a dead thread: end the process with :data:`THREAD_DIED_EXIT`."""
    log.critical("the role fails: %s", reason)
    logging.shutdown()
    os._exit(THREAD_DIED_EXIT)


def guarded_thread(name: str, target: Callable[[], None], on_death: OnDeath = exit_role) -> threading.Thread:
    """A daemon thread running ``target``; if it raises, the death is logged, counted and ``on_death``
    gets a one-line reason. A target that returns ends the thread normally."""

    def run() -> None:
        try:
            target()
        except BaseException as exc:
            DEATHS[name] += 1
            log.critical("thread %s died", name, exc_info=exc)
            on_death(f"thread {name} died: {type(exc).__name__}: {exc}")

    return threading.Thread(target=run, name=name, daemon=True)
