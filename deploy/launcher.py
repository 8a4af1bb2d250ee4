"""``udwer run``: a whole local run as separate OS processes talking only over Zenoh.

Start order: router → learner (its first weights) → expert → evaluation actor → training actors.
The launcher then supervises: it keeps ``processes.json`` current, draws the progress bar from the
learner's metrics, and restarts a crashed process with a backoff and a limit (``deploy/supervise.py``),
the router too, on the same endpoint with the same arguments (every role reconnects to it and resends
what went unacknowledged meanwhile). The run ends when the learner exits 0; stragglers get SIGTERM, then SIGKILL.
SIGINT/SIGTERM to the launcher ends every child within 5 s (the learner checkpoints first), and
``udwer run --resume RUN_DIR`` continues such a run, once a check in a process of its own has found every
file its roles would read of this udwer's format (:func:`format_refusal`); else it starts none of them. A
fresh run checks the one kind of file its roles read at start that it did not write, the guidance datasets
of ``run.guidance``, here (:func:`guidance_refusal`), before it makes the run directory.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh
from tqdm import tqdm

from deploy.summary import build_summary, format_table
from deploy.supervise import (
    BAD_INPUT_EXIT,
    STRAGGLER_GRACE_S,
    backoff,
    part_record,
    read_launch,
    restart_decision,
    write_launch,
)
from learner.guidance_data import read_guidance
from protocol.bus import Inbox
from protocol.codec import ProtocolError, encode
from protocol.config import Config, save_config
from protocol.guard import THREAD_DIED_EXIT
from protocol.keys import Keys
from protocol.messages import Control, Metrics
from protocol.records import FormatError
from protocol.transport import guarded_subscriber, session_config, set_from_signal_handler, wait_alive

log = logging.getLogger(__name__)

INTERRUPT_GRACE_S = 4.0


class RunDirInUse(RuntimeError):
    """The run directory holds an earlier run's outputs; they are never overwritten silently."""


@dataclasses.dataclass
class Child:
    role: str
    ident: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    restarts: int = 0
    exit_code: int | None = None
    crashes: list[dict] = dataclasses.field(default_factory=list)
    restart_at: float | None = None
    stopped_by: str | None = None

    def start(self) -> None:
        with self.log_path.open("ab") as out:
            self.proc = subprocess.Popen(self.argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.exit_code = None

    def poll(self) -> int | None:
        if self.proc is not None and self.exit_code is None:
            self.exit_code = self.proc.poll()
        return self.exit_code

    def record(self) -> dict:
        return {"role": self.role, "id": self.ident, "pid": self.proc.pid if self.proc else None,
                "exit_code": self.exit_code, "restarts": self.restarts, "crashes": self.crashes,
                "stopped_by": self.stopped_by, "log": str(self.log_path)}


def free_endpoint() -> str:
    """A loopback TCP endpoint on a port the OS just reported free."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    proto, _, rest = endpoint.partition("/")
    host, _, port = rest.rpartition(":")
    return (host.strip("[]"), int(port)) if proto == "tcp" and port.isdigit() else None


def endpoint_in_use(endpoint: str) -> bool:
    address = tcp_address(endpoint)
    if address is None:
        return False
    with socket.socket(socket.AF_INET6 if ":" in address[0] else socket.AF_INET) as sock:
        sock.settimeout(0.5)
        return sock.connect_ex(address) == 0


def wait_listening(endpoint: str, child: Child, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if child.poll() is not None:
            raise RuntimeError(f"router exited with code {child.exit_code}; see {child.log_path}")
        if tcp_address(endpoint) is None or endpoint_in_use(endpoint):
            return
        time.sleep(0.05)
    raise RuntimeError(f"router did not listen on {endpoint} within {timeout:.0f}s")


def prepare_run_dir(cfg: Config, run_id: str, run_dir: Path, overwrite: bool) -> None:
    """A fresh run directory with ``config.json`` and ``launch.json``; an earlier run's is refused unless
    ``overwrite``."""
    if run_dir.exists() and any(run_dir.iterdir()):
        if not overwrite:
            raise RunDirInUse(f"{run_dir} holds an earlier run (expert recordings, logs, checkpoints); pick "
                              "another --run-dir, pass --resume to continue it, or --overwrite to delete it first")
        shutil.rmtree(run_dir)
    (run_dir / "logs").mkdir(parents=True)
    save_config(cfg, run_dir / "config.json")
    write_launch(run_dir, run_id, [])


def format_refusal(config: Path, run_dir: Path, journal_dir: Path) -> str | None:
    """Why the roles of the run in ``run_dir`` (configured by ``config``, its actors' journals in
    ``journal_dir``) would refuse a file they read at start (None: they would not): ``deploy/formats.py``,
    in a process of its own."""
    done = subprocess.run([sys.executable, "-m", "deploy.formats", str(config), str(run_dir), str(journal_dir)],
                          capture_output=True, text=True, stdin=subprocess.DEVNULL, check=False)
    if done.returncode == 0:
        return None
    last = (done.stderr.strip().splitlines() or ["(it printed nothing)"])[-1]
    if done.returncode == BAD_INPUT_EXIT:
        return last
    return f"the check of its files' formats failed (exit {done.returncode}): {last}"


def guidance_refusal(cfg: Config) -> str | None:
    """Why the learner would refuse a dataset of ``run.guidance`` at start (None: it would not), read with its
    own reader (:func:`~learner.guidance_data.read_guidance`, which needs no torch: the launcher can run it);
    a resumed run's check (:func:`format_refusal`) reads them with the rest."""
    try:
        read_guidance(cfg.run.guidance)
    except (FormatError, ProtocolError) as exc:
        return str(exc)
    return None


def refuses_guidance(cfg: Config, run_dir: Path) -> bool:
    """Log why a fresh run in ``run_dir`` cannot start on its ``run.guidance`` datasets and return True, before
    anything is started or made (either bus); False if the learner would take them."""
    refused = guidance_refusal(cfg)
    if refused is not None:
        log.error("cannot start a run in %s: %s; no role started (there is no migration: give run.guidance "
                  "datasets this udwer wrote)", run_dir, refused)
    return refused is not None


class Launcher:
    def __init__(self, cfg: Config, run_id: str, run_dir: Path, listen: str, progress: bool = True,
                 overwrite: bool = False, resume: bool = False) -> None:
        self.cfg, self.run_id, self.run_dir, self.listen = cfg, run_id, run_dir, listen
        self.keys = Keys(run_id)
        self.progress = progress
        self.children: list[Child] = []
        self.interrupted = threading.Event()
        self.latest_metrics: dict[tuple[str, str], dict[str, float]] = {}
        self.failure: str | None = None
        self.handler_death: str | None = None
        self.config_path = run_dir / "config.json"
        self.journal_dir = run_dir / "journal"
        self.parts: list[dict] = read_launch(run_dir)["parts"] if resume else []
        if not resume:
            prepare_run_dir(cfg, run_id, run_dir, overwrite)

    def _argv(self, role: str, *extra: str) -> list[str]:
        return [sys.executable, "-m", "deploy.cli", role, "--config", str(self.config_path),
                "--run-id", self.run_id, "--connect", self.listen, *extra]

    def _spawn(self, role: str, ident: str, argv: list[str]) -> Child:
        child = Child(role, ident, argv, self.run_dir / "logs" / f"{role}-{ident}.log")
        child.start()
        self.children.append(child)
        self.write_processes()
        return child

    def write_processes(self) -> None:
        tmp = self.run_dir / "processes.json.tmp"
        tmp.write_text(json.dumps([c.record() for c in self.children], indent=2))
        tmp.replace(self.run_dir / "processes.json")

    def _on_metrics(self, msg: Metrics) -> None:
        self.latest_metrics[(msg.role, msg.id)] = msg.values

    def _subscribe_metrics(self, session: zenoh.Session, inbox: Inbox[Metrics]) -> zenoh.Subscriber:
        """Every role's metrics into ``inbox``, guarded: a handler that raises fails the run (:meth:`_handler_died`)."""
        return guarded_subscriber(session, self.keys.metrics_all, inbox.on, self._handler_died)

    def _handler_died(self, reason: str) -> None:
        """A handler of the launcher's own subscriber died on Zenoh's thread (logged and counted by the
        guard): the supervision ends the run as failed, naming it, and stops every role."""
        if self.handler_death is None:
            self.handler_death = reason

    def run(self) -> dict:
        if endpoint_in_use(self.listen):
            raise RuntimeError(f"{self.listen} is already in use; pass --listen with a free endpoint")
        start = time.time()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: set_from_signal_handler(self.interrupted))
        router = self._spawn("router", "0", [sys.executable, "-m", "deploy.cli", "router", "--listen", self.listen])
        try:
            wait_listening(self.listen, router)
            with zenoh.open(session_config("client", connect=[self.listen])) as session:
                inbox = Inbox(Metrics, self._on_metrics)
                sub = self._subscribe_metrics(session, inbox)
                try:
                    try:
                        self._start_roles(session)
                    except RuntimeError as exc:
                        self.failure = str(exc)
                    if not self.interrupted.is_set() and self.failure is None:
                        self._supervise()
                    if self.interrupted.is_set() or self.failure is not None:
                        session.put(self.keys.control, encode(Control(command="shutdown", reason="interrupted")))
                finally:
                    sub.undeclare()
                launcher_errors = inbox.errors
        finally:
            self._stop_all()
        status = "interrupted" if self.interrupted.is_set() else "failed" if self.failure else "ended"
        parts = [*self.parts, part_record(start, status, [c.record() for c in self.children])]
        write_launch(self.run_dir, self.run_id, parts)
        summary = build_summary(self.run_dir, self.cfg, self.children, self.latest_metrics,
                                launcher_errors, time.time() - start, self.failure,
                                self.interrupted.is_set(), parts)
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary

    def _start_roles(self, session: zenoh.Session) -> None:
        learner = self._spawn("learner", "0", self._argv("learner", "--run-dir", str(self.run_dir)))
        self._await_alive(session, self.keys.alive("learner", 0), learner)
        if self.cfg.method.uses_expert:
            expert = self._spawn("expert", "0", self._argv("expert", "--id", "0", "--run-dir", str(self.run_dir)))
            self._await_alive(session, self.keys.alive("expert", "0"), expert)
            if self.cfg.expert.backend == "human":
                url = (self.run_dir / "expert" / "0.url").read_text().strip()
                log.info("operator page: %s  (open it in a browser to fly the actors that ask for help)", url)
        self._spawn("evaluator", "eval", self._argv("actor", "--eval", "--journal", str(self.journal_dir)))
        for i in range(self.cfg.run.actors):
            self._spawn("actor", str(i), self._argv("actor", "--id", str(i), "--journal", str(self.journal_dir)))

    def _await_alive(self, session: zenoh.Session, key: str, child: Child) -> None:
        timeout = self.cfg.transport.startup_timeout_s
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self.interrupted.is_set():
            if wait_alive(session, key, timeout=0.5):
                return
            if child.poll() is not None:
                refused = " (it refused a file of another format)" if child.exit_code == BAD_INPUT_EXIT else ""
                raise RuntimeError(f"{child.role} {child.ident} exited with code {child.exit_code} at start{refused}; "
                                   f"see {child.log_path}")
        if not self.interrupted.is_set():
            raise RuntimeError(f"{child.role} {child.ident} did not come up within {timeout:.0f} s; see {child.log_path}")

    def _supervise(self) -> None:
        bar = tqdm(total=self.cfg.step_budget, unit="step", dynamic_ncols=True, disable=not self.progress or None,
                   desc=f"udwer {self.cfg.run.algo}")
        learner = next(c for c in self.children if c.role == "learner")
        try:
            while not self.interrupted.is_set():
                self._update_bar(bar)
                if self.handler_death is not None:
                    self.failure = f"the launcher's {self.handler_death}"
                    return
                if learner.poll() == 0:
                    return
                for child in self.children:
                    self.failure = self._watch(child)
                    if self.failure is not None:
                        return
                self.interrupted.wait(0.2)
        finally:
            self._update_bar(bar)
            bar.close()
            self.write_processes()

    def _watch(self, child: Child) -> str | None:
        """Restart a crashed child once its backoff has passed; why the run fails, if it must."""
        now = time.monotonic()
        if child.restart_at is not None:
            if now >= child.restart_at:
                child.restart_at = None
                child.restarts += 1
                child.start()
                self.write_processes()
            return None
        code = child.poll()
        if code is None or (code == 0 and child.role != "router"):
            return None
        child.crashes.append({"exit_code": child.exit_code, "wall_time": time.time()})
        crash_times = [c["wall_time"] for c in child.crashes]
        reason = restart_decision(code, crash_times, time.time())
        if reason is not None:
            return f"{child.role} {child.ident} exited with code {child.exit_code} ({reason}); see {child.log_path}"
        delay = backoff(crash_times, time.time(), self.cfg.transport.departure_grace_s)
        log.warning("%s %s exited with %s%s; restarting in %.0f s", child.role, child.ident, child.exit_code,
                    " (one of its threads died; see its log)" if code == THREAD_DIED_EXIT else "", delay)
        child.restart_at = now + delay
        self.write_processes()
        return None
    def _update_bar(self, bar: tqdm) -> None:
        m = self.latest_metrics.get(("learner", "0"))
        if not m:
            return
        bar.n = min(int(m["env_steps"]), int(bar.total or 0))
        bar.set_postfix(episodes=int(m["episodes"]), ret=f"{m['recent_return']:.0f}",
                        expert=f"{100 * m['expert_share']:.1f}%", upd_s=f"{m['updates_per_s']:.0f}",
                        eval=f"{m['last_eval']:.0f}", refresh=False)
        bar.refresh()

    def _stop_all(self, grace: float = STRAGGLER_GRACE_S) -> None:
        """Wait for the roles to exit on their own (they got ``stop``), then SIGTERM, then SIGKILL.

        Interrupted, the roles get SIGTERM at once (the learner checkpoints on it) and SIGKILL after
        ``INTERRUPT_GRACE_S``, so every process is gone within 5 s."""
        roles = [c for c in self.children if c.role != "router"]
        routers = [c for c in self.children if c.role == "router"]
        interrupted = self.interrupted.is_set()
        term_wait = INTERRUPT_GRACE_S if interrupted else 20.0
        for group, wait_first in ((roles, grace if self.failure is None and not interrupted else 0.0),
                                  (routers, 0.0)):
            deadline = time.monotonic() + wait_first
            while time.monotonic() < deadline and any(c.poll() is None for c in group):
                time.sleep(0.1)
            for sig, wait in ((signal.SIGTERM, term_wait), (signal.SIGKILL, 5.0)):
                alive = [c for c in group if c.poll() is None]
                for c in alive:
                    assert c.proc is not None, "a child that polls alive was started"
                    os.kill(c.proc.pid, sig)
                    c.stopped_by = sig.name
                deadline = time.monotonic() + wait
                while time.monotonic() < deadline and any(c.poll() is None for c in alive):
                    time.sleep(0.05)
        for c in self.children:
            if c.proc is not None:
                c.proc.wait()
                c.poll()
        self.write_processes()


def run(cfg: Config, run_id: str, run_dir: Path, listen: str, progress: bool = True, overwrite: bool = False,
        resume: bool = False) -> int:
    if not resume and refuses_guidance(cfg, run_dir):
        return 2
    try:
        launcher = Launcher(cfg, run_id, run_dir, listen, progress, overwrite, resume)
    except (RunDirInUse, FileNotFoundError) as exc:
        log.error("%s", exc)
        return 2
    refused = format_refusal(launcher.config_path, run_dir, launcher.journal_dir) if resume else None
    if refused is not None:
        log.error("cannot resume %s: %s; no role started (there is no migration: resume it with the udwer that "
                  "wrote it)", run_dir, refused)
        return 2
    try:
        summary = launcher.run()
    except RuntimeError as exc:
        log.error("%s", exc)
        return 1
    print(format_table(summary))
    if summary["status"] == "interrupted":
        return 130
    return 0 if summary["status"] == "ok" else 1
