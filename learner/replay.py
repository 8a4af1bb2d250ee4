"""Preallocated replay ring buffer holding eq. 4's tuple plus the human flag and bookkeeping."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from protocol.messages import TransitionChunk

from learner.sampling import Sampler, UniformSampler
from learner.weighting import Weighting


class Batch(NamedTuple):
    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    discount: np.ndarray
    weight: np.ndarray
    human: np.ndarray
    agent_action: np.ndarray
    index: np.ndarray


class ReplayBuffer:
    """Ring buffer of ``capacity`` transitions; ``weighting`` and ``sampler`` see every write.

    A batch's loss weights are the weighting's N·ω_i (eq. 5 and variants) times the sampler's
    importance weights (1 for uniform sampling).

    Truncated transitions are stored as not terminated, so the target bootstraps through a time limit
    and stops only at a true terminal state.
    """

    def __init__(self, capacity: int, obs_dim: int, weighting: Weighting, sampler: Sampler | None = None) -> None:
        self.capacity = capacity
        self.weighting = weighting
        self.sampler = sampler or UniformSampler()
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros(capacity, np.int64)
        self.reward = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, bool)
        self.discount = np.zeros(capacity, np.float32)
        self.b = np.zeros(capacity, np.float32)
        self.human = np.zeros(capacity, bool)
        self.agent_action = np.zeros(capacity, np.int64)
        self.cursor = 0
        self.size = 0
        self.inserted = 0

    def add(self, chunk: TransitionChunk) -> None:
        n = len(chunk)
        if n > self.capacity:
            raise ValueError(f"chunk of {n} rows exceeds buffer capacity {self.capacity}")
        idx = (self.cursor + np.arange(n)) % self.capacity
        overwritten = idx[idx < self.size]
        if overwritten.size:
            self.weighting.remove(self.b[overwritten], self.human[overwritten])
        self.obs[idx] = chunk.obs
        self.next_obs[idx] = chunk.next_obs
        self.action[idx] = chunk.action
        self.reward[idx] = chunk.reward
        self.terminated[idx] = chunk.terminated
        self.discount[idx] = chunk.discount
        self.b[idx] = chunk.b
        self.human[idx] = chunk.human
        self.agent_action[idx] = chunk.agent_action
        self.weighting.insert(chunk.b, chunk.human)
        self.sampler.on_write(idx, self.human[idx])
        self.cursor = int((self.cursor + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        self.inserted += n

    def sample(self, batch_size: int, rng: np.random.Generator, step: int = 0) -> Batch:
        return self.sample_many(batch_size, 1, rng, step)[0]

    def sample_many(self, batch_size: int, count: int, rng: np.random.Generator, step: int = 0) -> list[Batch]:
        """``count`` batches drawn in one call (one gather per field); the buffer must not change while
        they are used, and a prioritised sampler wants ``count`` = 1 (its priorities change per batch)."""
        idx, importance = self.sampler.sample_many(self.size, batch_size, count, rng, step)
        human = self.human[idx]
        b = self.b[idx]
        weight = np.stack([self.weighting.weights(b[j], human[j]) for j in range(count)]) * importance
        fields = dict(obs=self.obs[idx], action=self.action[idx], reward=self.reward[idx], next_obs=self.next_obs[idx],
                      terminated=self.terminated[idx], discount=self.discount[idx], weight=weight, human=human,
                      agent_action=self.agent_action[idx], index=idx)
        return [Batch(**{name: value[j] for name, value in fields.items()}) for j in range(count)]

    @property
    def human_fraction(self) -> float:
        return float(self.human[: self.size].mean()) if self.size else 0.0
