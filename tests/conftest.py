"""Shared fixtures: free loopback endpoints, unique run ids, and launching ``udwer`` as a reaped subprocess."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import torch
from browser import BrowserMissing

from deploy.launcher import free_endpoint

MAKE_CERTS = Path(__file__).resolve().parent.parent / "deploy" / "tls" / "make-certs.sh"


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Train as the learner process does (one torch thread); on a busy machine more threads only contend."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item):
    """A browser test with no browser fails with the one line that says what to install, not a traceback."""
    try:
        return (yield)
    except BrowserMissing as exc:
        missing = str(exc)
    pytest.fail(missing, pytrace=False)


@pytest.fixture
def endpoint() -> str:
    return free_endpoint()


@pytest.fixture
def run_id() -> str:
    return f"test-{uuid.uuid4().hex[:10]}"


SMALL_RUN = [
    "--set", "learner.learning_starts=256", "--set", "learner.batch_size=64",
    "--set", "learner.weights_every=20", "--set", "eval.episodes=3", "--set", "eval.screen_episodes=0",
    "--set", "eval.every_steps=1000", "--set", "network.hidden=[64, 64]", "--set", "run.stop_when_solved=false",
]
"""A small run that goes its whole length: a 3-episode evaluation can judge it solved early (one did at
2,038 steps), and the tests count its steps exactly."""

ROLES_RUN_TOML = ("[run]\nsteps = 1200\n[learner]\nlearning_starts = 256\nbatch_size = 64\nweights_every = 20\n"
                  "[network]\nhidden = [32, 32]\n[eval]\nepisodes = 2\nscreen_episodes = 0\nevery_steps = 100000\n")
"""A run config for roles started one by one with ``udwer <role>``: 1200 env steps, a 2-episode final eval."""


def check_roles_run(run_dir: Path) -> None:
    """The learner's stats of a finished ``ROLES_RUN_TOML`` run: everything stored, nothing lost, weights moved."""
    stats = json.loads((run_dir / "learner_stats.json").read_text())
    t = stats["transitions"]
    assert t["stored"] == t["sent"] == 1200 and t["lost"] == 0
    assert stats["expert_steps"] > 0 and stats["weight_version"] > 1
    assert stats["final_eval"]["episodes"] == 2
    assert stats["learner_protocol_errors"] == 0


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def leftover_children(run_dir: Path) -> list[dict]:
    """Children listed in processes.json that are still running."""
    path = run_dir / "processes.json"
    records = json.loads(path.read_text()) if path.exists() else []
    return [r for r in records if r["pid"] and pid_alive(r["pid"])]


def wait_for_env_steps(run_dir: Path, steps: int, timeout: float = 120.0) -> None:
    """Wait until the learner's metrics.jsonl in ``run_dir`` reports more than ``steps`` env steps."""
    metrics = run_dir / "metrics.jsonl"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if metrics.exists() and any(json.loads(line)["env_steps"] > steps for line in metrics.read_text().splitlines()):
            return
        time.sleep(0.5)
    raise AssertionError(f"{run_dir} never passed {steps} env steps")


def reap_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def start_udwer(args: list[str]) -> subprocess.Popen:
    """``udwer`` in its own process group (so a test can always reap all of it)."""
    return subprocess.Popen([sys.executable, "-m", "deploy.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def run_udwer(args: list[str], run_dir: Path, timeout: float) -> tuple[subprocess.CompletedProcess, dict, list]:
    """Run ``udwer`` to completion; returns (result, summary.json, children still alive after it exited).

    Whatever happens, no process of the run outlives the call.
    """
    proc = start_udwer(args)
    try:
        out, _ = proc.communicate(timeout=timeout)
        leftover = leftover_children(run_dir)
    finally:
        reap_group(proc)
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, ""), summary, leftover


def make_tls_material(host: str, ip: str, out: Path) -> Path:
    """Run ``deploy/tls/make-certs.sh`` into ``out``: certificates, passwords and Zenoh configs."""
    subprocess.run([str(MAKE_CERTS), host, ip, str(out)], check=True, capture_output=True, text=True)
    return out
