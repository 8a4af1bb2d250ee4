"""``udwer run --bus memory``: the whole job in one process, on the in-memory bus and a virtual clock.

The roles are the processes' own objects (``Learner``, ``ExpertService``, ``EvaluationActor``,
``TrainingActor`` with its lanes, outbox, journal, acks and credits), built on endpoints of one
:class:`~protocol.memory_bus.MemoryNetwork` and stepped by a :class:`~protocol.memory_bus.Simulation`
in the launcher's start order. No decision depends on wall time, and torch and numpy each run on one
thread, so the same config and seed give the same run, bit for bit: ``evals.jsonl``, ``episodes.jsonl``
and the final weights. The run directory holds what a Zenoh run's does (``summary.json`` with
``"bus": "memory"``), except per-role logs: every role logs to this process's log.

A person cannot be simulated: ``expert.backend = "human"`` is refused here. With ``network`` faults and a
list of :class:`~protocol.memory_bus.Fault` the same job runs on a network that loses, delays and
duplicates messages, and with roles killed and restarted at chosen points (``tests/test_simulated_faults.py``).

A role's handler or guarded thread that dies fails the run (``protocol/guard.py``): the failure names the
role and what died, and it counts among ``thread_deaths`` as a process's exit 70 does on Zenoh.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import signal
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from actors.evaluator import EvaluationActor
from actors.policy import one_blas_thread
from actors.runner import TrainingActor
from deploy.launcher import RunDirInUse, prepare_run_dir, refuses_guidance
from deploy.summary import build_summary, format_table
from deploy.supervise import STRAGGLER_GRACE_S, part_record, write_launch
from expert_service.main import program_expert
from learner.service import Learner
from protocol.bus import Inbox, Role
from protocol.config import Config, ConfigError
from protocol.guard import THREAD_DIED_EXIT
from protocol.keys import Keys
from protocol.memory_bus import Fault, MemoryBus, MemoryNetwork, NetworkFaults, Simulation, Slot, VirtualClock
from protocol.messages import Metrics
from protocol.transport import stop_on_signals

log = logging.getLogger(__name__)

NO_FAULTS = NetworkFaults()

MAX_VIRTUAL_S = 7 * 24 * 3600.0
"""A run that has not ended after a simulated week is stuck (every role waiting on another)."""


def check_simulable(cfg: Config) -> None:
    """Raise :class:`ConfigError` for what the in-memory bus cannot run."""
    if cfg.method.uses_expert and cfg.expert.backend == "human":
        raise ConfigError("--bus memory: expert.backend = \"human\" needs a person at the operator page, who is "
                          "neither simulated nor repeatable; run it on the Zenoh bus (the default), or pick "
                          "--expert heuristic or noisy")


def repeatable(cfg: Config) -> Config:
    """``cfg`` with the learner on one torch thread (an automatic choice follows the machine's load, and a
    different thread count can change the last bits of a sum)."""
    if cfg.learner.threads:
        return cfg
    return dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, threads=1))


@dataclasses.dataclass
class SimulatedRole:
    """A role's entry in ``processes.json`` and the summary: no pid, restarts as the faults made them, a
    death (``network.deaths``) as a crash with exit 70."""

    slot: Slot
    role: str
    ident: str
    network: MemoryNetwork

    def record(self) -> dict:
        died = [t for name, t, _ in self.network.deaths if name == self.slot.name]
        crashes = [{"exit_code": None, "virtual_time": t} for t in self.slot.killed_at]
        crashes += [{"exit_code": THREAD_DIED_EXIT, "virtual_time": t} for t in died]
        exit_code = (THREAD_DIED_EXIT if died else 128 + signal.SIGTERM if self.slot.terminated
                     else 0 if self.slot.done else None)
        return {"role": self.role, "id": self.ident, "pid": None, "exit_code": exit_code,
                "restarts": self.slot.restarts, "crashes": crashes,
                "stopped_by": "SIGTERM" if self.slot.terminated else None, "log": None}


class MemoryRun:
    """One job on the in-memory bus; :meth:`run` returns its summary."""

    def __init__(self, cfg: Config, run_id: str, run_dir: Path, overwrite: bool = False,
                 network: NetworkFaults = NO_FAULTS, faults: Sequence[Fault] = (), stop: threading.Event | None = None,
                 network_seed: int | None = None) -> None:
        check_simulable(cfg)
        self.cfg, self.run_id, self.run_dir = repeatable(cfg), run_id, run_dir
        self.keys = Keys(run_id)
        self.stop = stop or threading.Event()
        prepare_run_dir(self.cfg, run_id, run_dir, overwrite)
        self.clock = VirtualClock()
        seed = cfg.run.seed if network_seed is None else network_seed
        self.network = MemoryNetwork(self.clock, seed, network)
        self.sim = Simulation(self.network, list(faults))
        self.roles: list[SimulatedRole] = []
        self.latest_metrics: dict[tuple[str, str], dict[str, float]] = {}
        self.stragglers_due: float | None = None

    def _add(self, role: str, ident: str, start: Callable[[MemoryBus], Role]) -> Slot:
        slot = self.sim.add(f"{role}-{ident}", start)
        self.roles.append(SimulatedRole(slot, role, ident, self.network))
        return slot

    def inject(self, kind: str, at_steps: int, down_s: float, role: str = "") -> None:
        """A :class:`~protocol.memory_bus.Fault` once the learner has stored ``at_steps`` env steps: ``kind``
        "stop" (``role``, e.g. "actor-0", killed and started again ``down_s`` later), "router" or "partition"."""
        def due() -> bool:
            learner = self.learner
            return learner is not None and learner.core.replay.inserted >= at_steps

        self.sim.faults.append(Fault(kind, due, down_s, role))

    @property
    def learner(self) -> Learner | None:
        """The learner's current incarnation (None while a fault has it down)."""
        role = self.sim.slot("learner-0").role
        return role if isinstance(role, Learner) else None

    def run(self) -> dict:
        cfg, keys, run_dir, stop = self.cfg, self.keys, self.run_dir, self.stop
        journal = run_dir / "journal"
        start, cpu = time.time(), time.process_time()
        threads = torch.get_num_threads()
        observer = self.network_observer()
        try:
            with one_blas_thread():
                self._add("learner", "0", lambda bus: Learner(cfg, bus, keys, run_dir, stop))
                if cfg.method.uses_expert:
                    self._add("expert", "0", lambda bus: program_expert(cfg, bus, keys, "0", run_dir, stop))
                self._add("evaluator", "eval", lambda bus: EvaluationActor(cfg, bus, keys, stop, journal))
                for i in range(cfg.run.actors):
                    self._add("actor", str(i), functools.partial(self._actor, i))
                ended = self.sim.run(self._finished, MAX_VIRTUAL_S)
        finally:
            self.sim.close()
            observer.close()
            torch.set_num_threads(threads)
        interrupted = stop.is_set()
        deaths = self.network.deaths
        failure = "; ".join(f"{name} failed at {t:.1f} s virtual: {reason}" for name, t, reason in deaths) or None
        if failure is None and not (ended or interrupted):
            failure = f"the simulated run was stuck at {self.clock.now():.0f} s virtual"
        status = "interrupted" if interrupted else "failed" if failure else "ended"
        parts = [part_record(start, status, [r.record() for r in self.roles])]
        write_launch(run_dir, self.run_id, parts)
        (run_dir / "processes.json").write_text(json.dumps([r.record() for r in self.roles], indent=2))
        summary = build_summary(run_dir, cfg, self.roles, self.latest_metrics, 0, time.time() - start, failure,
                                interrupted, parts)
        summary["bus"] = "memory"
        summary["cpu_seconds"] = round(time.process_time() - cpu, 1)
        summary["virtual_seconds"] = round(self.clock.now(), 1)
        summary["network"] = {"dropped": self.network.dropped, "duplicated": self.network.duplicated}
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary

    def _finished(self) -> bool:
        """Every role done; once the learner is, the others have ``STRAGGLER_GRACE_S`` (virtual) to follow,
        then the rest are ended, as the launcher ends them."""
        if self.sim.slot("learner-0").done and self.stragglers_due is None:
            self.stragglers_due = self.clock.now() + STRAGGLER_GRACE_S
            self.sim.call_at(self.stragglers_due, self.sim.terminate_stragglers)
        return all(s.done for s in self.sim.slots)

    def _actor(self, process: int, bus: MemoryBus) -> TrainingActor:
        return TrainingActor(self.cfg, bus, self.keys, process, self.stop, self.run_dir / "journal")

    def network_observer(self) -> MemoryBus:
        """An endpoint of the launcher's own: the roles' latest metrics, for the summary."""
        bus = MemoryBus(self.network, "launcher")
        inbox = Inbox(Metrics, lambda msg: self.latest_metrics.__setitem__((msg.role, msg.id), msg.values))
        bus.subscribe(self.keys.metrics_all, inbox.on)
        return bus


def run(cfg: Config, run_id: str, run_dir: Path, overwrite: bool = False) -> int:
    """``udwer run --bus memory``; the exit code of ``udwer run`` (0 done, 1 failed, 2 refused, 130 interrupted)."""
    if refuses_guidance(cfg, run_dir):
        return 2
    try:
        job = MemoryRun(cfg, run_id, run_dir, overwrite, stop=stop_on_signals())
    except RunDirInUse as exc:
        log.error("%s", exc)
        return 2
    summary = job.run()
    print(format_table(summary))
    if summary["status"] == "interrupted":
        return 130
    return 0 if summary["status"] == "ok" else 1
