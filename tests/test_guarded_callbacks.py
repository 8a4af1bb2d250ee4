"""The Zenoh callbacks outside the roles' buses (the launcher's, the bench's) run guarded like every role's
handlers: one that raises is counted and fails its process visibly, it does not die silently on Zenoh's
thread (the operator page's subscribers: ``tests/test_operator_web.py``)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import zenoh

from deploy.launcher import Launcher
from protocol.bus import Inbox
from protocol.codec import encode
from protocol.config import load_config
from protocol.guard import DEATHS, THREAD_DIED_EXIT
from protocol.keys import Keys
from protocol.messages import Metrics
from protocol.transport import session_config


def test_a_launcher_subscriber_that_raises_fails_the_run(endpoint, run_id, tmp_path, monkeypatch):
    """The launcher's metrics handler raises on Zenoh's thread: counted, and its supervision ends the run as
    failed, naming the handler (it does not supervise on with the roles' metrics gone)."""
    launcher = Launcher(load_config(None, []), run_id, tmp_path / "run", endpoint, progress=False)
    monkeypatch.setattr(launcher, "_on_metrics", lambda msg: 1 / 0)
    key = Keys(run_id).metrics_all
    before = DEATHS[key]
    with zenoh.open(session_config("router", listen=[endpoint])), \
            zenoh.open(session_config("client", connect=[endpoint])) as session, \
            zenoh.open(session_config("client", connect=[endpoint])) as role:
        sub = launcher._subscribe_metrics(session, Inbox(Metrics, launcher._on_metrics))
        try:
            deadline = time.monotonic() + 10
            while launcher.handler_death is None and time.monotonic() < deadline:
                role.put(Keys(run_id).metrics("actor", 0), encode(Metrics(role="actor", id="0", values={})))
                time.sleep(0.05)
        finally:
            sub.undeclare()
    reason = f"subscriber {key} died: ZeroDivisionError: division by zero"
    assert launcher.handler_death == reason and DEATHS[key] == before + 1
    learner = launcher._spawn("learner", "0", [sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        launcher._supervise()
    finally:
        assert learner.proc is not None
        os.kill(learner.proc.pid, signal.SIGKILL)
        learner.proc.wait()
    assert launcher.failure == f"the launcher's {reason}"


def test_a_bench_subscriber_that_raises_ends_the_bench_with_the_thread_died_code(endpoint, run_id):
    """The weights subscriber of ``udwer bench`` builds the policy on Zenoh's thread; a raise there ends the
    bench with exit 70 and the handler named, where it would have waited out every broadcast for nothing."""
    script = ("import zenoh\nfrom actors.policy import NumpyQNetwork\nfrom deploy import bench\n"
              "from protocol.keys import Keys\nfrom protocol.transport import session_config\n"
              "NumpyQNetwork.from_weights = staticmethod(lambda weights: 1 / 0)\n"
              f"with zenoh.open(session_config('router', listen=['{endpoint}'])), \\\n"
              f"        zenoh.open(session_config('client', connect=['{endpoint}'])) as a, \\\n"
              f"        zenoh.open(session_config('client', connect=['{endpoint}'])) as b:\n"
              f"    bench.bench_weights(a, b, Keys('{run_id}'), bench.Sizes(quick=True), {{}})\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == THREAD_DIED_EXIT, done.stderr
    assert f"subscriber {Keys(run_id).weights} died" in done.stderr and "ZeroDivisionError" in done.stderr
