"""The training actor's Zenoh shell: the env loop around :class:`ActorCore`, and the bus.

One pass: apply the newest weights → wait for a rate-limiter credit → ``core.select`` → ``env.step`` →
``core.observe`` → its transitions join the outbox (chunked, resent until acknowledged), and so does a
finished episode's summary. With a person as the expert (``expert.backend = "human"``) the actor also
owns an :class:`OperatorLink`: it learns the operator's state and shows its steps while watched. With
a journal directory, an actor restarted after a crash continues the dead incarnation's counters, chunk
numbering and unacknowledged chunks and summaries (``actors/journal.py``); the episode it was in is counted as aborted.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import zenoh

from actors.core import ActorCore
from actors.expert_client import ExpertClient
from actors.journal import ActorProgress, Journal
from actors.node import ActorNode
from actors.operator_link import OperatorLink, operator_render_mode
from actors.outbox import Outbox
from protocol.codec import encode
from protocol.config import Config
from protocol.envs import make_env
from protocol.keys import Keys
from protocol.messages import ActorStatus, Metrics
from protocol.transport import wait_alive

log = logging.getLogger(__name__)


class TrainingActor:
    def __init__(self, cfg: Config, session: zenoh.Session, keys: Keys, actor_id: int, stop: threading.Event,
                 journal_dir: Path | None = None) -> None:
        self.cfg, self.session, self.keys, self.actor_id, self.stop = cfg, session, keys, actor_id, stop
        self.node = ActorNode(session, keys, actor_id, "actor")
        human = cfg.method.uses_expert and cfg.expert.backend == "human"
        self.env = make_env(cfg.run.env_id, render_mode=operator_render_mode(cfg.run.env_id, human))
        obs_dim, n_actions = int(self.env.observation_space.shape[0]), int(self.env.action_space.n)
        self.expert = (ExpertClient(session, keys.expert_act, cfg.control.query_timeout_s, n_actions)
                       if cfg.method.uses_expert else None)
        self.core = ActorCore(cfg, actor_id, obs_dim, n_actions, self.expert.ask if self.expert else None)
        self.link = (OperatorLink(session, keys, actor_id, self.env, cfg.run.env_id, time.monotonic,
                                  [self.core.guidance.on_operator_state]) if human else None)
        n = cfg.run.actors
        self.budget_steps = cfg.run.steps // n + (1 if actor_id < cfg.run.steps % n else 0)
        self.publisher = session.declare_publisher(keys.transitions(actor_id), congestion_control=zenoh.CongestionControl.BLOCK)
        journal = Journal(journal_dir / f"actor-{actor_id}.journal", obs_dim) if journal_dir else None
        episode_key = keys.episodes(actor_id)
        self.outbox = Outbox(actor_id, obs_dim, cfg.transport.chunk_size, self.publisher.put,
                             cfg.transport.resend_after_s, journal, lambda payload: session.put(episode_key, payload))
        self.aborted = 0

    def _resume(self) -> None:
        """Take up an earlier incarnation's counters; the episode it was in when it died is aborted."""
        progress = self.outbox.restore()
        if progress is None:
            return
        cut = progress.episode_length > 0
        self.core.resume(progress.steps, progress.episodes + cut, progress.episodes - progress.aborted,
                         progress.expert_steps, progress.expert_budget_used)
        self.aborted = progress.aborted + cut
        log.info("actor %d resumes at %d env steps, chunk %d (%d unacknowledged, %d rows to chunk, "
                 "%d episode summaries unacknowledged)%s", self.actor_id, progress.steps, self.outbox.next_seq,
                 len(self.outbox.unacked), len(self.outbox.rows), len(self.outbox.summaries.pending),
                 "; its episode in progress is aborted" if cut else "")

    def _progress(self, episode_over: bool = False) -> ActorProgress:
        core = self.core
        return ActorProgress(core.steps, core.episodes, core.expert_steps, core.control.used,
                             0 if episode_over else core.ep_len, self.aborted)

    def _apply_weights(self) -> None:
        weights = self.node.inbound.take_weights(self.core.version)
        if weights is not None and weights.version != self.core.version:
            self.core.set_weights(weights)

    def _wait_credit(self) -> bool:
        """Block until the rate limiter grants the next step; resend unacked chunks meanwhile.

        Raises if the learner has been gone for ``transport.learner_gone_s`` (a multi-host run whose
        learner died).
        """
        inbound, gone_after = self.node.inbound, self.cfg.transport.learner_gone_s
        if inbound.allowed_steps > self.core.steps:
            return True
        self.outbox.flush()
        last_seen = next_check = time.monotonic()
        while not self.stop.is_set():
            if inbound.wait_credit(self.core.steps, timeout=0.2):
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
                    raise RuntimeError(f"actor {self.actor_id}: no learner for {gone_after:.0f} s")
        return False

    def _acknowledge(self) -> None:
        inbound = self.node.inbound
        self.outbox.ack(inbound.acked_seq, inbound.acked_episodes)
        self.outbox.resend_due()

    def status(self, done: bool) -> ActorStatus:
        core = self.core
        return ActorStatus(actor_id=self.actor_id, env_steps=core.steps, episodes=core.episodes,
                           chunks_sent=self.outbox.chunks_sent, transitions_sent=self.outbox.transitions_sent,
                           resent_chunks=self.outbox.resent_chunks, expert_steps=core.expert_steps,
                           expert_timeouts=self.expert.timeouts if self.expert else 0,
                           weight_versions=len(core.versions_used), aborted=self.aborted, done=done)

    def _report(self) -> None:
        core = self.core
        self._acknowledge()
        self.session.put(self.keys.actor_status(self.actor_id), encode(self.status(done=False)))
        self.session.put(self.keys.metrics("actor", self.actor_id), encode(Metrics(
            role="actor", id=str(self.actor_id), values={
                "env_steps": core.steps, "episodes": core.episodes, "expert_steps": core.expert_steps,
                "lambda": min(core.control.last_lambda, 1e30), "weight_version": core.version,
                "protocol_errors": self.protocol_errors})))

    def run(self) -> None:
        if self.node.fetch_latest_weights(timeout=self.cfg.transport.startup_timeout_s, stop=self.stop) is None:
            raise RuntimeError("no weights from the learner")
        self._apply_weights()
        self._resume()
        core = self.core
        obs, _ = self.env.reset(seed=int(core.rng.integers(2**31)))
        next_report = time.monotonic()
        while core.steps < self.budget_steps and not self.stop.is_set() and not self.node.inbound.stop.is_set():
            self._apply_weights()
            if not self._wait_credit():
                break
            episode, t = core.episodes, core.ep_len
            decision = core.select(obs)
            next_obs, reward, terminated, truncated, _ = self.env.step(decision.action)
            rows, summary = core.observe(obs, decision, float(reward), next_obs, terminated, truncated)
            self.outbox.add(rows, self._progress())
            if self.link is not None:
                self.link.publish(episode, t + 1, next_obs, decision.b, core.lam, decision.source, decision.action,
                                  float(reward), summary.ret if summary is not None else core.ep_return)
            obs = next_obs
            if summary is not None:
                self.outbox.add_summary(summary)
                obs, _ = self.env.reset()
            if time.monotonic() >= next_report:
                next_report = time.monotonic() + self.cfg.transport.metrics_every_s
                self._report()
        interrupted = self.stop.is_set() or self.node.inbound.shutdown.is_set()
        self.outbox.add(core.flush(obs), self._progress(episode_over=not interrupted))
        self._drain()
        self.session.put(self.keys.actor_status(self.actor_id), encode(self.status(done=not interrupted)))
        log.info("actor %d done: %d steps, %d episodes, %d expert steps, %d chunks (%d resent), "
                 "%d episode summaries resent by this incarnation", self.actor_id, core.steps, core.episodes,
                 core.expert_steps, self.outbox.chunks_sent, self.outbox.resent_chunks, self.outbox.resent_summaries)

    @property
    def protocol_errors(self) -> int:
        return (self.node.protocol_errors + (self.expert.protocol_errors if self.expert else 0)
                + (self.link.protocol_errors if self.link else 0))

    def _drain(self) -> None:
        """Flush the last chunk and resend until the learner has acknowledged every chunk and summary."""
        self.outbox.flush()
        deadline = time.monotonic() + self.cfg.transport.drain_timeout_s
        inbound = self.node.inbound
        while time.monotonic() < deadline and not self.stop.is_set():
            if inbound.wait_acked(self.outbox.chunks_sent, self.core.finished, timeout=0.2):
                self.outbox.ack(inbound.acked_seq, inbound.acked_episodes)
                return
            self._acknowledge()
        log.warning("actor %d: %d chunks and %d episode summaries never acknowledged", self.actor_id,
                    len(self.outbox.unacked), len(self.outbox.summaries.pending))

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
        if self.expert is not None:
            self.expert.close()
        self.publisher.undeclare()
        self.outbox.close()
        self.node.close()
        self.env.close()
