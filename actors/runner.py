"""The training actor: env loop, MC-dropout uncertainty (eq. 1), control transfer (eq. 3), storage (eq. 4).

One step, in order: apply the newest weights → wait for a rate-limiter credit → M+1 batched forward
passes → b → expert or agent → ε-exploration on agent steps → ``env.step`` → the n-step return
completes the transition of step t − n + 1, which joins the outbox chunk; at episode end an
:class:`EpisodeSummary` goes out.
"""

from __future__ import annotations

import logging
import threading
import time

import gymnasium as gym
import numpy as np
import zenoh

from protocol.codec import encode
from protocol.config import Config
from protocol.keys import Keys
from protocol.messages import ActorStatus, EpisodeSummary, Metrics
from protocol.transport import wait_alive

from actors.control import ControlTransfer, linear_schedule
from actors.episode import outcome
from actors.expert_client import ExpertClient
from actors.nstep import NStepReturns
from actors.node import ActorNode
from actors.outbox import Outbox
from actors.policy import NumpyQNetwork
from actors.uncertainty import decision_uncertainty

log = logging.getLogger(__name__)

LEARNER_GONE_S = 60.0


def make_env(env_id: str) -> gym.Env:
    env = gym.make(env_id)
    if not isinstance(env.action_space, gym.spaces.Discrete):
        raise ValueError(f"{env_id}: udwer needs a discrete action space, got {env.action_space}")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        raise ValueError(f"{env_id}: udwer needs a flat Box observation space, got {env.observation_space}")
    return env


class TrainingActor:
    def __init__(self, cfg: Config, session: zenoh.Session, keys: Keys, actor_id: int, stop: threading.Event) -> None:
        self.cfg, self.session, self.keys, self.actor_id, self.stop = cfg, session, keys, actor_id, stop
        self.node = ActorNode(session, keys, actor_id, "actor")
        self.env = make_env(cfg.run.env_id)
        self.n_actions = int(self.env.action_space.n)
        self.obs_dim = int(self.env.observation_space.shape[0])
        self.rng = np.random.default_rng(cfg.actor_seed(actor_id))
        n = cfg.run.actors
        self.budget_steps = cfg.run.steps // n + (1 if actor_id < cfg.run.steps % n else 0)
        c = cfg.control
        self.control = ControlTransfer(c.mode, c.threshold, c.rate_start, c.rate_end, c.rate_decay_steps,
                                       c.window, c.expert_budget // n)
        self.expert = ExpertClient(session, keys.expert_act, c.query_timeout_s, self.n_actions) if cfg.uses_expert else None
        self.publisher = session.declare_publisher(keys.transitions(actor_id), congestion_control=zenoh.CongestionControl.BLOCK)
        self.outbox = Outbox(actor_id, self.obs_dim, cfg.transport.chunk_size, self.publisher.put,
                             cfg.transport.resend_after_s)
        self.returns = NStepReturns(cfg.learner.n_step, cfg.learner.gamma)
        self.steps = 0
        self.episodes = 0
        self.expert_steps = 0
        self.versions_used: set[int] = set()
        self.policy: NumpyQNetwork | None = None
        self.version = -1

    def _apply_weights(self) -> None:
        weights = self.node.inbound.take_weights(self.version)
        if weights is not None and weights.version != self.version:
            self.policy = NumpyQNetwork(weights.params, weights.dropout)
            self.version = weights.version
            if self.policy.obs_dim != self.obs_dim or self.policy.n_actions != self.n_actions:
                raise ValueError(f"weights for {self.policy.obs_dim}→{self.policy.n_actions}, "
                                 f"env {self.cfg.run.env_id} is {self.obs_dim}→{self.n_actions}")

    def _wait_credit(self) -> bool:
        """Block until the rate limiter grants the next step; resend unacked chunks meanwhile.

        Raises if the learner has been gone for LEARNER_GONE_S (a multi-host run whose learner died).
        """
        inbound = self.node.inbound
        if inbound.allowed_steps > self.steps:
            return True
        self.outbox.flush()
        last_seen = next_check = time.monotonic()
        while not self.stop.is_set():
            if inbound.wait_credit(self.steps, timeout=0.2):
                return True
            if inbound.stop.is_set():
                return False
            self.outbox.ack(inbound.acked_seq)
            self.outbox.resend_due()
            now = time.monotonic()
            if now >= next_check:
                next_check = now + 5.0
                if wait_alive(self.session, self.keys.alive("learner", 0), timeout=1.0):
                    last_seen = now
                elif now - last_seen > LEARNER_GONE_S:
                    raise RuntimeError(f"actor {self.actor_id}: no learner for {LEARNER_GONE_S:.0f} s")
        return False

    def _choose(self, obs: np.ndarray, episode: int, t: int) -> tuple[int, float, bool, int]:
        """(action, b, human, agent_action) for one step (eqs. 1-3, then ε on agent steps).

        ``phil`` asks the expert about every step and lets it decide to take over (PHIL's human
        supervisor); every other method hands over only at b ≥ λ."""
        u = self.cfg.uncertainty
        q_det, q_mc = self.policy.mc_q_values(obs, u.passes, self.rng)
        agent_action = int(np.argmax(q_det))
        b = decision_uncertainty(q_mc, agent_action, u.scalar, u.tau_inv)
        global_t = self.steps * self.cfg.run.actors
        if self.expert is not None:
            reply = None
            if self.cfg.run.algo == "phil":
                if self.control.budget_left:
                    reply = self.expert.ask(self.actor_id, episode, t, obs, agent_action, b, kind="watch")
            elif self.control.expert_acts(b, global_t):
                reply = self.expert.ask(self.actor_id, episode, t, obs, agent_action, b)
            takes_over = reply is not None and reply.intervene
            self.control.record_step(takes_over)
            if takes_over:
                return reply.action, b, True, agent_action
        e = self.cfg.exploration
        if self.rng.random() < linear_schedule(e.eps_start, e.eps_end, e.eps_decay_steps, global_t):
            return int(self.rng.integers(self.n_actions)), b, False, agent_action
        return agent_action, b, False, agent_action

    def status(self, done: bool) -> ActorStatus:
        return ActorStatus(actor_id=self.actor_id, env_steps=self.steps, episodes=self.episodes,
                           chunks_sent=self.outbox.chunks_sent, transitions_sent=self.outbox.transitions_sent,
                           resent_chunks=self.outbox.resent_chunks, expert_steps=self.expert_steps,
                           expert_timeouts=self.expert.timeouts if self.expert else 0,
                           weight_versions=len(self.versions_used), done=done)

    def run(self) -> None:
        if self.node.fetch_latest_weights(timeout=120.0, stop=self.stop) is None:
            raise RuntimeError("no weights from the learner")
        self._apply_weights()
        episode_key = self.keys.episodes(self.actor_id)
        status_key = self.keys.actor_status(self.actor_id)
        metrics_key = self.keys.metrics("actor", self.actor_id)
        obs, _ = self.env.reset(seed=int(self.rng.integers(2**31)))
        ep_return, ep_len, ep_expert = 0.0, 0, 0
        next_metrics = time.monotonic()
        while self.steps < self.budget_steps and not self.stop.is_set() and not self.node.inbound.stop.is_set():
            self._apply_weights()
            if not self._wait_credit():
                break
            action, b, human, agent_action = self._choose(obs, self.episodes, ep_len)
            next_obs, reward, terminated, truncated, _ = self.env.step(action)
            self.outbox.add(self.returns.step(obs, action, float(reward), next_obs, terminated, truncated,
                                              (b, human, agent_action, self.version, self.episodes)))
            self.versions_used.add(self.version)
            self.steps += 1
            ep_return += float(reward)
            ep_len += 1
            ep_expert += int(human)
            self.expert_steps += int(human)
            obs = next_obs
            if terminated or truncated:
                summary = EpisodeSummary(actor_id=self.actor_id, episode=self.episodes, ret=ep_return, length=ep_len,
                                         expert_steps=ep_expert, outcome=outcome(terminated, float(reward)),
                                         env_steps=self.steps, policy_version=self.version)
                self.session.put(episode_key, encode(summary))
                self.episodes += 1
                ep_return, ep_len, ep_expert = 0.0, 0, 0
                obs, _ = self.env.reset()
            if time.monotonic() >= next_metrics:
                next_metrics = time.monotonic() + self.cfg.transport.metrics_every_s
                self.outbox.ack(self.node.inbound.acked_seq)
                self.outbox.resend_due()
                self.session.put(status_key, encode(self.status(done=False)))
                self.session.put(metrics_key, encode(Metrics(role="actor", id=str(self.actor_id), values={
                    "env_steps": self.steps, "episodes": self.episodes, "expert_steps": self.expert_steps,
                    "lambda": min(self.control.last_lambda, 1e30),
                    "weight_version": self.version, "protocol_errors": self.protocol_errors})))
        self.outbox.add(self.returns.flush(obs))
        self._drain()
        self.session.put(status_key, encode(self.status(done=True)))
        log.info("actor %d done: %d steps, %d episodes, %d expert steps, %d chunks (%d resent)", self.actor_id,
                 self.steps, self.episodes, self.expert_steps, self.outbox.chunks_sent, self.outbox.resent_chunks)

    @property
    def protocol_errors(self) -> int:
        return self.node.protocol_errors + (self.expert.protocol_errors if self.expert else 0)

    def _drain(self) -> None:
        """Flush the last chunk and resend until the learner has acknowledged every chunk."""
        self.outbox.flush()
        deadline = time.monotonic() + 120.0
        inbound = self.node.inbound
        while time.monotonic() < deadline and not self.stop.is_set():
            if inbound.wait_acked(self.outbox.chunks_sent, timeout=0.2):
                self.outbox.ack(inbound.acked_seq)
                return
            self.outbox.ack(inbound.acked_seq)
            self.outbox.resend_due()
        log.warning("actor %d: %d chunks never acknowledged", self.actor_id, len(self.outbox.unacked))

    def close(self) -> None:
        if self.expert is not None:
            self.expert.close()
        self.publisher.undeclare()
        self.node.close()
        self.env.close()
