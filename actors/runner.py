"""The training actor process's Zenoh shell: the loop over its lanes (:mod:`actors.lanes`), and the bus.

One pass: apply the newest weights (one subscription and one policy per process, shared by the lanes)
→ every lane with a rate-limiter credit steps, from one batched MC pass (``step_ready``); a lane
without one is skipped and its partial chunk sent, and the process waits only when no lane may step →
each lane's transitions join its outbox (chunked, resent until acknowledged), and so does a finished
episode's summary. Each lane is a logical actor on the bus: its own transitions, episodes, status and
credits keys, liveliness token, expert querier and journal. With a person as the expert
(``expert.backend = "human"``, one env per process) the lane also owns an :class:`OperatorLink`: it
learns the operator's state and shows its steps while watched. With a journal directory, a process
restarted after a crash continues each lane from its journal: the dead incarnation's counters, chunk
numbering and unacknowledged chunks and summaries (``actors/journal.py``); the episode each lane was in
is counted as aborted.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from pathlib import Path

import zenoh

from actors.core import ActorCore
from actors.expert_client import ExpertClient
from actors.journal import Journal
from actors.lanes import Lane, step_ready
from actors.node import ActorNode
from actors.operator_link import OperatorLink, operator_render_mode
from actors.outbox import Outbox
from actors.policy import NumpyQNetwork
from protocol.codec import encode
from protocol.config import Config
from protocol.envs import facts, make_env
from protocol.keys import Keys
from protocol.messages import Metrics
from protocol.transport import wait_alive

log = logging.getLogger(__name__)


@dataclasses.dataclass
class LaneBus:
    """A lane's own Zenoh entities."""

    publisher: zenoh.Publisher
    expert: ExpertClient | None
    link: OperatorLink | None

    @property
    def protocol_errors(self) -> int:
        return (self.expert.protocol_errors if self.expert else 0) + (self.link.protocol_errors if self.link else 0)

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
        if self.expert is not None:
            self.expert.close()
        self.publisher.undeclare()


class TrainingActor:
    def __init__(self, cfg: Config, session: zenoh.Session, keys: Keys, process: int, stop: threading.Event,
                 journal_dir: Path | None = None) -> None:
        """Actor process ``process`` (0 … run.actors − 1), hosting logical actors ``cfg.lane_ids(process)``."""
        if not 0 <= process < cfg.run.actors:
            raise ValueError(f"actor process {process}: run.actors = {cfg.run.actors} (processes 0 .. {cfg.run.actors - 1})")
        self.cfg, self.session, self.keys, self.process, self.stop = cfg, session, keys, process, stop
        ids = cfg.lane_ids(process)
        self.node = ActorNode(session, keys, "actor", ids)
        self.buses: list[LaneBus] = []
        self.lanes = [self._lane(i, journal_dir) for i in ids]
        self.version = -1

    def _lane(self, actor_id: int, journal_dir: Path | None) -> Lane:
        cfg, session, keys = self.cfg, self.session, self.keys
        human = cfg.method.uses_expert and cfg.expert.backend == "human"
        env = make_env(cfg.run.env_id, render_mode=operator_render_mode(cfg.run.env_id, human))
        obs_dim, n_actions, _ = facts(env)
        expert = (ExpertClient(session, keys.expert_act, cfg.control.query_timeout_s, n_actions)
                  if cfg.method.uses_expert else None)
        core = ActorCore(cfg, actor_id, obs_dim, n_actions, expert.ask if expert else None)
        link = (OperatorLink(session, keys, actor_id, env, cfg.run.env_id, time.monotonic,
                             [core.guidance.on_operator_state] if core.guidance else []) if human else None)
        publisher = session.declare_publisher(keys.transitions(actor_id), congestion_control=zenoh.CongestionControl.BLOCK)
        journal = Journal(journal_dir / f"actor-{actor_id}.journal", obs_dim) if journal_dir else None
        episode_key = keys.episodes(actor_id)
        outbox = Outbox(actor_id, obs_dim, cfg.transport.chunk_size, publisher.put, cfg.transport.resend_after_s,
                        journal, lambda payload: session.put(episode_key, payload))
        self.buses.append(LaneBus(publisher, expert, link))
        return Lane(cfg, core, env, outbox, link)

    def _apply_weights(self) -> None:
        weights = self.node.inbound.take_weights(self.version)
        if weights is not None and weights.version != self.version:
            policy = NumpyQNetwork(weights.params, weights.dropout)
            for lane in self.lanes:
                lane.core.set_policy(policy, weights.version)
            self.version = weights.version

    def _may_step(self, lane: Lane) -> bool:
        return self.node.inbound.may_step(lane.actor_id, lane.core.steps)

    def _wait_credit(self, active: list[Lane]) -> bool:
        """Block until the rate limiter grants a next step to one of the ``active`` lanes; send every
        partial chunk first and resend unacked chunks meanwhile.

        Raises if the learner has been gone for ``transport.learner_gone_s`` (a multi-host run whose
        learner died).
        """
        inbound, gone_after = self.node.inbound, self.cfg.transport.learner_gone_s
        for lane in active:
            lane.outbox.flush()
        steps = {lane.actor_id: lane.core.steps for lane in active}
        last_seen = next_check = time.monotonic()
        while not self.stop.is_set():
            if inbound.wait_credit(steps, timeout=0.2):
                return True
            if inbound.stop.is_set():
                return False
            self._acknowledge()
            now = time.monotonic()
            if now >= next_check:
                next_check = now + 5.0
                if wait_alive(self.session, self.keys.alive("learner", 0), timeout=1.0):
                    last_seen = now
                elif now - last_seen > gone_after:
                    raise RuntimeError(f"actor process {self.process}: no learner for {gone_after:.0f} s")
        return False

    def _acknowledge(self) -> None:
        for lane in self.lanes:
            grant = self.node.inbound.grants[lane.actor_id]
            lane.outbox.ack(grant.acked_seq, grant.acked_episodes)
            lane.outbox.resend_due()

    def _status_payload(self, i: int, done: bool) -> bytes:
        expert = self.buses[i].expert
        return encode(self.lanes[i].status(done, expert.timeouts if expert else 0))

    def _report(self) -> None:
        """Each lane's status and metrics; the process's own protocol errors (weights, control, credits)
        count once, with its first lane."""
        self._acknowledge()
        for i, (lane, bus) in enumerate(zip(self.lanes, self.buses)):
            core = lane.core
            self.session.put(self.keys.actor_status(lane.actor_id), self._status_payload(i, done=False))
            self.session.put(self.keys.metrics("actor", lane.actor_id), encode(Metrics(
                role="actor", id=str(lane.actor_id), values={
                    "env_steps": core.steps, "episodes": core.episodes, "expert_steps": core.expert_steps,
                    "lambda": min(core.control.last_lambda, 1e30), "weight_version": core.version,
                    "protocol_errors": bus.protocol_errors + (self.node.protocol_errors if i == 0 else 0)})))

    def run(self) -> None:
        if self.node.fetch_latest_weights(self.cfg.transport.startup_timeout_s, self.stop,
                                          self.node.inbound.stop) is None:
            raise RuntimeError("no weights from the learner")
        self._apply_weights()
        for lane in self.lanes:
            resumed = lane.start()
            if resumed is not None:
                log.info("%s", resumed)
        masks = self.lanes[0].core.rng.spawn(1)[0]
        inbound = self.node.inbound
        next_report = time.monotonic()
        while not self.stop.is_set() and not inbound.stop.is_set():
            active = [lane for lane in self.lanes if lane.active]
            if not active:
                break
            self._apply_weights()
            stepped = step_ready(active, masks, self._may_step)
            if not stepped and not self._wait_credit(active):
                break
            for lane in set(active).difference(stepped):
                lane.outbox.flush()
            if time.monotonic() >= next_report:
                next_report = time.monotonic() + self.cfg.transport.metrics_every_s
                self._report()
        interrupted = self.stop.is_set() or inbound.shutdown.is_set()
        for lane in self.lanes:
            lane.finish(episode_over=not interrupted)
        self._drain()
        for i, lane in enumerate(self.lanes):
            self.session.put(self.keys.actor_status(lane.actor_id), self._status_payload(i, done=not interrupted))
            core, outbox = lane.core, lane.outbox
            log.info("actor %d done: %d steps, %d episodes, %d expert steps, %d chunks (%d resent), "
                     "%d episode summaries resent by this incarnation", lane.actor_id, core.steps, core.episodes,
                     core.expert_steps, outbox.chunks_sent, outbox.resent_chunks, outbox.resent_summaries)

    def _drain(self) -> None:
        """Resend until the learner has acknowledged every lane's chunks and summaries."""
        deadline = time.monotonic() + self.cfg.transport.drain_timeout_s
        sent = {lane.actor_id: (lane.outbox.chunks_sent, lane.core.finished) for lane in self.lanes}
        while time.monotonic() < deadline and not self.stop.is_set():
            done = self.node.inbound.wait_acked(sent, timeout=0.2)
            self._acknowledge()
            if done:
                return
        for lane in self.lanes:
            if lane.outbox.unacked or lane.outbox.summaries.pending:
                log.warning("actor %d: %d chunks and %d episode summaries never acknowledged", lane.actor_id,
                            len(lane.outbox.unacked), len(lane.outbox.summaries.pending))

    def close(self) -> None:
        for lane, bus in zip(self.lanes, self.buses):
            bus.close()
            lane.outbox.close()
            lane.env.close()
        self.node.close()
