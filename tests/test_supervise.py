"""The launcher's restart policy: backoff, its cap from the config, the restart limit; which exits are clean."""

from __future__ import annotations

import pytest

from deploy.summary import ended_cleanly
from deploy.supervise import (
    BACKOFF_S,
    BAD_INPUT_EXIT,
    MAX_BACKOFF_S,
    MAX_RESTARTS,
    RESTART_WINDOW_S,
    backoff,
    restart_decision,
)
from protocol.guard import THREAD_DIED_EXIT


@pytest.mark.parametrize("grace", [0.5, 3.0, 15.0, 60.0])
def test_a_restart_waits_at_most_half_the_departure_grace(grace):
    """A restarting actor's token is gone from its crash on; the learner must not take it for finished."""
    now = 1000.0
    for crashes in range(1, 8):
        delay = backoff([now - k for k in range(crashes)], now, grace)
        assert 0 < delay <= grace / 2 and delay <= MAX_BACKOFF_S
        assert delay == min(BACKOFF_S * 2 ** (crashes - 1), MAX_BACKOFF_S, grace / 2)


def test_the_backoff_doubles_within_the_window_and_starts_over_after_it():
    now = 10_000.0
    assert [backoff([now - 1] * (k - 1) + [now], now, 15.0) for k in (1, 2, 3)] == [1.0, 2.0, 4.0]
    assert backoff([now - RESTART_WINDOW_S - 1, now], now, 15.0) == BACKOFF_S


def test_more_than_the_restart_limit_within_the_window_fails_the_run():
    now = 10_000.0
    assert restart_decision(1, [now] * MAX_RESTARTS, now) is None
    assert "crashes within" in restart_decision(1, [now] * (MAX_RESTARTS + 1), now)
    assert restart_decision(1, [now - RESTART_WINDOW_S - 1] * MAX_RESTARTS + [now], now) is None


def test_a_role_that_refused_its_files_is_not_restarted_even_at_its_first_exit():
    """A file of another format is refused again at every restart: the run fails at once, naming why."""
    now = 10_000.0
    assert "another format" in restart_decision(BAD_INPUT_EXIT, [now], now)
    assert restart_decision(THREAD_DIED_EXIT, [now], now) is None
    assert restart_decision(128 + 15, [now], now) is None


def test_only_exit_0_or_the_launchers_own_sigterm_is_a_clean_end():
    assert ended_cleanly({"exit_code": 0, "stopped_by": None})
    assert ended_cleanly({"exit_code": 143, "stopped_by": "SIGTERM"})
    assert not ended_cleanly({"exit_code": 143, "stopped_by": None})
    assert not ended_cleanly({"exit_code": -9, "stopped_by": "SIGKILL"})
    assert not ended_cleanly({"exit_code": 1, "stopped_by": "SIGTERM"})
