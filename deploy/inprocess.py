"""The cores of one run wired together in one process, without a bus: for tests and benchmarks.

The same objects the processes run (``ActorCore``, ``LearnerCore``, an expert backend) in the order a
transition takes: ``select`` → ``env.step`` → ``observe`` → chunk → ``ingest`` → ``train`` → weights
back to the actor every ``learner.weights_every`` updates. Chunks are handed over whole, so nothing is
lost or duplicated here by construction; the bus's accounting is tested elsewhere.
"""

from __future__ import annotations

import numpy as np
import torch

from actors.core import ActorCore
from actors.evaluator import play_greedy
from actors.policy import NumpyQNetwork
from expert_service.backends import make_expert
from learner.core import LearnerCore
from protocol.config import Config
from protocol.envs import facts, make_env
from protocol.messages import InterventionReply, InterventionRequest, chunk_of


def local_expert(cfg: Config):
    """The configured expert backend answering requests directly (what ``ExpertService`` does per query)."""
    e = cfg.expert
    expert = make_expert(e.backend, cfg.run.env_id, e.delay_steps, e.wrong_rate, cfg.actor_seed(1000))

    def ask(request: InterventionRequest) -> InterventionReply:
        return expert.answer(request).reply("local")

    return ask


class InProcessRun:
    """One training actor and the learner, stepped in lockstep by the replay ratio."""

    def __init__(self, cfg: Config) -> None:
        torch.set_num_threads(1)
        self.cfg = cfg
        self.env = make_env(cfg.run.env_id)
        obs_dim, n_actions, _ = facts(self.env)
        self.learner = LearnerCore(cfg, obs_dim, n_actions)
        self.actor = ActorCore(cfg, 0, obs_dim, n_actions, local_expert(cfg) if cfg.method.uses_expert else None)
        self.actor.set_weights(self.learner.weights())
        self.rows: list = []
        self.seq = 0
        self.obs_dim = obs_dim
        self.episodes: list = []
        self.obs: np.ndarray | None = None

    def _send(self, force: bool = False) -> None:
        size = self.cfg.transport.chunk_size
        while self.rows and (force or len(self.rows) >= size):
            self.learner.ingest(chunk_of(0, self.seq, self.rows[:size], self.obs_dim))
            self.rows = self.rows[size:]
            self.seq += 1

    def run(self, steps: int) -> None:
        """Take ``steps`` more env steps, training as the rate limiter allows after every chunk; a later
        call continues the episode in progress."""
        obs = self.obs
        if obs is None:
            obs, _ = self.env.reset(seed=int(self.actor.rng.integers(2**31)))
        for _ in range(steps):
            decision = self.actor.select(obs)
            next_obs, reward, terminated, truncated, _ = self.env.step(decision.action)
            rows, summary = self.actor.observe(obs, decision, float(reward), next_obs, terminated, truncated)
            self.rows += rows
            obs = next_obs
            if summary is not None:
                self.episodes.append(summary)
                obs, _ = self.env.reset()
            self._send()
            version = self.learner.version
            self.learner.train()
            if self.learner.version != version:
                self.actor.set_weights(self.learner.weights())
        self.obs = obs

    def finish(self) -> None:
        """End the run: the transitions still in the actor's n-step window go to the learner, which runs
        the updates then due (all of a demonstration's training, for one that ends the run)."""
        self.rows += self.actor.flush(self.obs)
        self._send(force=True)
        self.learner.train()
        self.actor.set_weights(self.learner.weights())

    def greedy_returns(self, episodes: int, seed: int = 12345) -> np.ndarray:
        """Returns of ``episodes`` greedy episodes of the agent alone, with the learner's current weights."""
        w = self.learner.weights()
        env = make_env(self.cfg.run.env_id)
        try:
            returns, _ = play_greedy(env, NumpyQNetwork(w.params, w.dropout), episodes, seed, self.actor.outcome)
        finally:
            env.close()
        return returns
