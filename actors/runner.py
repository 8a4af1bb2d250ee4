"""The training actor process's shell: its lanes (:mod:`actors.lanes`) stepped over the bus.

One :meth:`TrainingActor.step`: apply the newest weights (one subscription and one policy per process,
shared by the lanes) → every lane with a rate-limiter credit steps, from one batched MC pass
(``step_ready``); a lane without one is skipped and its partial chunk sent → each lane takes the acks its
credits carry and resends what is due (every step, whether it stepped or waits) → status and metrics on
their cadence. When no lane may step, the step returns and the actor sleeps until a message comes (a
credit) or the next resend or report is due. Each lane is a logical actor on the bus: its own
transitions, episodes, status and credits keys, liveliness token, expert querier and journal. With a
person as the expert (``expert.backend = "human"``, one env per process) the lane also owns an
:class:`OperatorLink`: it learns the operator's state and shows its steps while watched. With a journal
directory, a process restarted after a crash continues each lane from its journal: the dead
incarnation's counters, chunk numbering and unacknowledged chunks and summaries (``actors/journal.py``);
the episode each lane was in is counted as aborted. At the end every lane's last rows are chunked and
resent until acknowledged, then its last metrics go out and its final status (``done``), which is resent
until the learner has logged it (``Credits.final_status``): the learner counts what the lane sent from it.
Both waits together last at most ``transport.drain_timeout_s``. An interrupted actor sends its status once.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import threading
from pathlib import Path

import numpy as np

from actors.core import ActorCore
from actors.expert_client import ExpertClient
from actors.journal import Journal, journal_path
from actors.lanes import Lane, step_ready
from actors.node import ActorNode
from actors.operator_link import OperatorLink, operator_render_mode
from actors.outbox import Outbox
from actors.policy import NumpyQNetwork
from protocol.bus import Bus, run_steps
from protocol.codec import encode
from protocol.config import Config
from protocol.envs import facts, make_env
from protocol.keys import Keys
from protocol.messages import Metrics
from protocol.resend import Resender

log = logging.getLogger(__name__)


LEARNER_CHECK_S = 5.0
WAIT_S = 0.2
RETRY_S = 0.5


@dataclasses.dataclass
class LaneBus:
    """A lane's own parts on the bus."""

    expert: ExpertClient | None
    link: OperatorLink | None

    @property
    def protocol_errors(self) -> int:
        return (self.expert.protocol_errors if self.expert else 0) + (self.link.protocol_errors if self.link else 0)

    def close(self) -> None:
        if self.link is not None:
            self.link.close()


class TrainingActor:
    def __init__(self, cfg: Config, bus: Bus, keys: Keys, process: int, stop: threading.Event,
                 journal_dir: Path | None = None) -> None:
        """Actor process ``process`` (0 … run.actors − 1), hosting logical actors ``cfg.lane_ids(process)``."""
        if not 0 <= process < cfg.run.actors:
            raise ValueError(f"actor process {process}: run.actors = {cfg.run.actors} (processes 0 .. {cfg.run.actors - 1})")
        self.cfg, self.bus, self.keys, self.process, self.stop = cfg, bus, keys, process, stop
        self.clock = bus.clock
        ids = cfg.lane_ids(process)
        self.node = ActorNode(bus, keys, "actor", ids)
        self.buses: list[LaneBus] = []
        self.lanes = [self._lane(i, journal_dir) for i in ids]
        self.version = -1
        self.phase = "start"
        self.started = self.last_seen = self.next_check = self.next_report = self.clock.now()
        self.drain_deadline = 0.0
        self.interrupted = False
        self.finals: list[Resender] = []
        self.masks: np.random.Generator | None = None

    def _lane(self, actor_id: int, journal_dir: Path | None) -> Lane:
        cfg, bus, keys, clock = self.cfg, self.bus, self.keys, self.clock
        human = cfg.method.uses_expert and cfg.expert.backend == "human"
        env = make_env(cfg.run.env_id, render_mode=operator_render_mode(cfg.run.env_id, human))
        obs_dim, n_actions, _ = facts(env)
        expert = (ExpertClient(bus, keys.expert_act, cfg.control.query_timeout_s, n_actions)
                  if cfg.method.uses_expert else None)
        core = ActorCore(cfg, actor_id, obs_dim, n_actions, expert.ask if expert else None, clock.now, clock.sleep)
        link = (OperatorLink(bus, keys, actor_id, env, cfg.run.env_id, clock.now,
                             [core.guidance.on_operator_state] if core.guidance else []) if human else None)
        journal = Journal(journal_path(journal_dir, actor_id), obs_dim) if journal_dir else None
        chunk_key, episode_key = keys.transitions(actor_id), keys.episodes(actor_id)
        outbox = Outbox(actor_id, obs_dim, cfg.transport.chunk_size, lambda payload: bus.put(chunk_key, payload),
                        cfg.transport.resend_after_s, journal, lambda payload: bus.put(episode_key, payload), clock)
        self.buses.append(LaneBus(expert, link))
        return Lane(cfg, core, env, outbox, link)

    def _apply_weights(self) -> None:
        weights = self.node.inbound.take_weights(self.version)
        if weights is not None and weights.version != self.version:
            policy = NumpyQNetwork.from_weights(weights)
            for lane in self.lanes:
                lane.core.set_policy(policy, weights.version)
            self.version = weights.version

    def _may_step(self, lane: Lane) -> bool:
        return self.node.inbound.may_step(lane.actor_id, lane.core.steps)

    def _acknowledge(self) -> None:
        """Every lane takes the acks its credits carry and resends what is due."""
        for lane in self.lanes:
            grant = self.node.inbound.grants[lane.actor_id]
            lane.outbox.ack(grant.acked_seq, grant.acked_episodes)
            lane.outbox.resend_due()

    def _next_resend(self) -> float:
        due = [d for lane in self.lanes for d in (lane.outbox.chunks.next_due(), lane.outbox.summaries.next_due())
               if d is not None]
        return min(due, default=WAIT_S)

    def _status_payload(self, i: int, done: bool) -> bytes:
        expert = self.buses[i].expert
        return encode(self.lanes[i].status(done, expert.timeouts if expert else 0))

    def _metrics_payload(self, i: int) -> bytes:
        """Lane ``i``'s metrics: its counters (with the steps an expert watched, a person's steps and handovers,
        and its share of the expert budget and what it has used of it, which the operator page shows), λ, the
        weights it acts with; the process's own protocol errors (weights, control, credits) count once, with its first lane."""
        lane, bus = self.lanes[i], self.buses[i]
        core = lane.core
        return encode(Metrics(role="actor", id=str(lane.actor_id), values={
            "env_steps": core.steps, "episodes": core.episodes, "expert_steps": core.expert_steps,
            "handovers": core.handovers, "watched": core.watched, "person_steps": core.person_steps,
            "person_handovers": core.person_handovers,
            "expert_budget": core.control.budget, "expert_budget_used": core.control.used,
            "lambda": min(core.control.last_lambda, 1e30), "weight_version": core.version,
            "protocol_errors": bus.protocol_errors + (self.node.protocol_errors if i == 0 else 0)}))

    def _report(self) -> None:
        """Each lane's status and metrics."""
        for i, lane in enumerate(self.lanes):
            self.bus.put(self.keys.actor_status(lane.actor_id), self._status_payload(i, done=False))
            self.bus.put(self.keys.metrics("actor", lane.actor_id), self._metrics_payload(i))

    def step(self) -> float | None:
        return getattr(self, f"_{self.phase}")()

    def _start(self) -> float | None:
        """Wait for the learner's first weights, then take up each lane's journal."""
        if self.stop.is_set():
            return None
        if self.node.inbound.stop.is_set():
            raise RuntimeError("the run ended before the learner's weights came")
        if self.node.fetch_latest_weights() is None:
            if self.clock.now() - self.started > self.cfg.transport.startup_timeout_s:
                raise RuntimeError("no weights from the learner")
            return RETRY_S
        self._apply_weights()
        for lane in self.lanes:
            resumed = lane.start()
            if resumed is not None:
                log.info("%s", resumed)
        self.masks = self.lanes[0].core.rng.spawn(1)[0]
        self.phase = "running"
        return 0.0

    def _running(self) -> float:
        active = [lane for lane in self.lanes if lane.active]
        if self.stop.is_set() or self.node.inbound.stop.is_set() or not active:
            self._finish()
            return 0.0
        self._apply_weights()
        assert self.masks is not None, "set when the actor started"
        stepped = step_ready(active, self.masks, self._may_step)
        for lane in set(active).difference(stepped):
            lane.outbox.flush()
        self._acknowledge()
        now = self.clock.now()
        if now >= self.next_report:
            self.next_report = now + self.cfg.transport.metrics_every_s
            self._report()
        if stepped:
            return 0.0
        self._check_learner(now)
        return min(WAIT_S, self._next_resend(), self.next_report - now)

    def _check_learner(self, now: float) -> None:
        """Raise if the learner has been gone for ``transport.learner_gone_s`` (a multi-host run whose
        learner died)."""
        if now < self.next_check:
            return
        self.next_check = now + LEARNER_CHECK_S
        if self.node.learner_alive():
            self.last_seen = now
        elif now - self.last_seen > self.cfg.transport.learner_gone_s:
            raise RuntimeError(f"actor process {self.process}: no learner for {self.cfg.transport.learner_gone_s:.0f} s")

    def _finish(self) -> None:
        self.interrupted = self.stop.is_set() or self.node.inbound.shutdown.is_set()
        for lane in self.lanes:
            lane.finish(episode_over=not self.interrupted)
        self.drain_deadline = self.clock.now() + self.cfg.transport.drain_timeout_s
        self.phase = "draining"

    def _draining(self) -> float | None:
        """Resend until the learner has acknowledged every lane's chunks and summaries; then the last
        metrics and status."""
        self._acknowledge()
        sent = {lane.actor_id: (lane.outbox.chunks_sent, lane.core.finished) for lane in self.lanes}
        if self.node.inbound.acked(sent):
            self._acknowledge()
        elif self.clock.now() < self.drain_deadline and not self.stop.is_set():
            return min(WAIT_S, self._next_resend())
        else:
            for lane in self.lanes:
                if lane.outbox.unacked or lane.outbox.summaries.pending:
                    log.warning("actor %d: %d chunks and %d episode summaries never acknowledged", lane.actor_id,
                                len(lane.outbox.unacked), len(lane.outbox.summaries.pending))
        for i, lane in enumerate(self.lanes):
            self.bus.put(self.keys.metrics("actor", lane.actor_id), self._metrics_payload(i))
            if self.interrupted:
                self.bus.put(self.keys.actor_status(lane.actor_id), self._status_payload(i, done=False))
            else:
                self.finals.append(Resender(functools.partial(self.bus.put, self.keys.actor_status(lane.actor_id)),
                                            self.cfg.transport.resend_after_s, self.clock))
                self.finals[-1].put(0, self._status_payload(i, done=True))
        self.phase = "closing"
        return self._closing()

    def _closing(self) -> float | None:
        """Resend each lane's final status until the learner has logged it (``Credits.final_status``), within
        what is left of ``transport.drain_timeout_s`` and while the learner has not shut the run down."""
        for lane, final in zip(self.lanes, self.finals):
            if self.node.inbound.grants[lane.actor_id].final_status:
                final.ack(1)
        waiting = [(lane, final) for lane, final in zip(self.lanes, self.finals) if final.pending]
        ended = self.stop.is_set() or self.node.inbound.shutdown.is_set()
        if waiting and self.clock.now() < self.drain_deadline and not ended:
            for _, final in waiting:
                final.resend_due()
            return min([WAIT_S, *(final.next_due() or 0.0 for _, final in waiting)])
        for lane, _ in waiting:
            log.warning("actor %d: its final status was never acknowledged", lane.actor_id)
        finals_resent = [final.resent for final in self.finals] or [0] * len(self.lanes)
        for lane, resent in zip(self.lanes, finals_resent):
            core, outbox = lane.core, lane.outbox
            log.info("actor %d done: %d steps, %d episodes, %d expert steps, %d chunks (%d resent), "
                     "%d episode summaries and its final status %d times resent by this incarnation", lane.actor_id,
                     core.steps, core.episodes, core.expert_steps, outbox.chunks_sent, outbox.resent_chunks,
                     outbox.resent_summaries, resent)
        return None

    def run(self) -> None:
        run_steps(self, self.bus)

    def close(self) -> None:
        for lane, bus in zip(self.lanes, self.buses):
            bus.close()
            lane.outbox.close()
            lane.env.close()
        self.node.close()
