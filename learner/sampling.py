"""Which replay entries a batch draws: uniformly, with the expert's share drawn from the expert's rows
(``udwer``), or by priority (the PHIL baseline).

A sampler sees every write (``on_write``, with the expert flags written), draws batch indices with
importance weights 1/(N·P(i)) (``sample``) and sees the result of every update on a batch it drew
(``after_update``): a prioritised one takes its new priorities from it, and says that its next draw
depends on it (``draws_after_each_update``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar, Protocol

import numpy as np

from learner.registry import Factory, build
from protocol import methods
from protocol.config import Config
from protocol.schedule import linear_schedule

if TYPE_CHECKING:
    from learner.ddqn import UpdateResult
    from learner.replay import Batch


class Sampler(Protocol):
    expert_scale: float
    """What scales the expert share now, 0-1 (``ReplayBuffer.scale_expert_share``: the learner's trust in the
    expert times the share's decay); a sampler with an expert share draws that share times it from the
    expert's rows."""
    draws_after_each_update: ClassVar[bool]
    """True: each update changes the draws (priorities), so the learner draws a pass's batches one at a
    time, each after the last update; False: a pass's batches are drawn in one call."""

    def on_write(self, idx: np.ndarray, expert: np.ndarray) -> None:
        """Entries ``idx`` were (over)written, the expert's where ``expert``."""

    def sample(self, size: int, batch: int, rng: np.random.Generator, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(indices, importance weights) of one batch from the first ``size`` entries."""

    def sample_many(self, size: int, batch: int, count: int, rng: np.random.Generator,
                    step: int) -> tuple[np.ndarray, np.ndarray]:
        """``count`` independent batches at once, as (count, batch) arrays: the same draws as ``count``
        calls of :meth:`sample` while the buffer and the priorities do not change in between."""

    def after_update(self, batch: Batch, result: UpdateResult) -> None:
        """The update on ``batch`` (drawn by this sampler) gave ``result``."""


def uniform_draw(size: int, batch: int, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` batches drawn uniformly from the first ``size`` entries, every importance weight 1."""
    return rng.integers(0, size, size=(count, batch)), np.ones((count, batch), np.float32)


class _Base:
    """One batch is ``sample_many``'s first; an update changes nothing (a prioritised sampler overrides both)."""

    draws_after_each_update: ClassVar[bool] = False

    def __init__(self) -> None:
        self.expert_scale = 1.0

    def sample(self: Sampler, size: int, batch: int, rng: np.random.Generator, step: int) -> tuple[np.ndarray, np.ndarray]:
        idx, importance = self.sample_many(size, batch, 1, rng, step)
        return idx[0], importance[0]

    def after_update(self, batch: Batch, result: UpdateResult) -> None:
        pass


class UniformSampler(_Base):
    def on_write(self, idx: np.ndarray, expert: np.ndarray) -> None:
        pass

    def sample_many(self, size: int, batch: int, count: int, rng: np.random.Generator,
                    step: int) -> tuple[np.ndarray, np.ndarray]:
        return uniform_draw(size, batch, count, rng)


class ExpertShareSampler(_Base):
    """Uniform within D_h and within D_m, with a share s = max(h·T, n_h/N) of each batch drawn from D_h, T
    the scale of the share (``expert_scale``: the trust in the expert times the share's decay).

    UDWER's weighting gives the expert rows at least a share h of the loss (``UdwerWeighting``).
    Under uniform sampling that share rides on the few expert rows a batch happens to draw, each
    weighing h·N/n_h: 500 with h = 0.5 and 1,000 expert rows among 1M, where a batch of 128 draws
    none 88 % of the time (0.999^128) and then carries no expert signal at all. Drawing s·B rows
    from D_h (stochastically rounded) with importance weights 1/(N·P(i)) keeps the loss of eq. 6 the
    same in expectation, while every batch holds about s·B expert rows whose loss weights the
    importance weights cancel to 1. When n_h/N ≥ h
    the target is plain uniform sampling, and that is what it draws.
    """

    def __init__(self, capacity: int, expert_share: float) -> None:
        super().__init__()
        self.expert_share = expert_share
        self.slot = np.full(capacity, -1, np.int64)
        self.members = np.zeros(capacity, np.int64)
        self.n_h = 0

    def on_write(self, idx: np.ndarray, expert: np.ndarray) -> None:
        expert = np.asarray(expert, bool)
        for i in idx[(self.slot[idx] >= 0) & ~expert]:
            self._remove(int(i))
        for i in idx[(self.slot[idx] < 0) & expert]:
            self.slot[i] = self.n_h
            self.members[self.n_h] = i
            self.n_h += 1

    def _remove(self, i: int) -> None:
        pos, last = self.slot[i], self.members[self.n_h - 1]
        self.members[pos] = last
        self.slot[last] = pos
        self.slot[i] = -1
        self.n_h -= 1

    def sample_many(self, size: int, batch: int, count: int, rng: np.random.Generator,
                    step: int) -> tuple[np.ndarray, np.ndarray]:
        """Batch j holds k_j = ⌊s·B + u_j⌋ rows from D_h first, then B − k_j rows from D_m."""
        n_h, share = self.n_h, self.expert_share * self.expert_scale
        if n_h == 0 or n_h >= share * size:
            return uniform_draw(size, batch, count, rng)
        k = (share * batch + rng.random(count)).astype(np.int64)
        from_expert = np.arange(batch) < k[:, None]
        machine = rng.integers(0, size, size=count * batch - int(k.sum()))
        drawn_expert = self.slot[machine] >= 0
        while drawn_expert.any():
            machine[drawn_expert] = rng.integers(0, size, size=int(drawn_expert.sum()))
            drawn_expert = self.slot[machine] >= 0
        idx = np.empty((count, batch), np.int64)
        idx[from_expert] = self.members[rng.integers(0, n_h, size=int(k.sum()))]
        idx[~from_expert] = machine
        importance = np.where(from_expert, n_h / (share * size), (size - n_h) / ((1.0 - share) * size))
        return idx, importance.astype(np.float32)


class ExpertOnlySampler(ExpertShareSampler):
    """Uniform over D_h alone, importance weights 1: the imitation baselines learn from the expert's rows
    only. While D_h is empty it draws uniformly (the imitation update skips rows of the agent)."""

    def __init__(self, capacity: int) -> None:
        super().__init__(capacity, 1.0)

    def sample_many(self, size: int, batch: int, count: int, rng: np.random.Generator,
                    step: int) -> tuple[np.ndarray, np.ndarray]:
        if self.n_h == 0:
            return uniform_draw(size, batch, count, rng)
        return self.members[rng.integers(0, self.n_h, size=(count, batch))], np.ones((count, batch), np.float32)


class SumTree:
    """A binary tree whose leaves hold non-negative masses and whose nodes hold their subtree's sum.

    Updates and prefix-sum lookups are O(log n) and vectorised over a batch.
    """

    def __init__(self, capacity: int) -> None:
        self.leaves = 1 << max(1, (capacity - 1).bit_length())
        self.nodes = np.zeros(2 * self.leaves, np.float64)

    @property
    def total(self) -> float:
        return float(self.nodes[1])

    def get(self, idx: np.ndarray) -> np.ndarray:
        return self.nodes[idx + self.leaves]

    def set(self, idx: np.ndarray, mass: np.ndarray) -> None:
        pos = np.asarray(idx, np.int64) + self.leaves
        self.nodes[pos] = mass
        pos = np.unique(pos // 2)
        while True:
            self.nodes[pos] = self.nodes[2 * pos] + self.nodes[2 * pos + 1]
            if pos[0] == 1:
                return
            pos = np.unique(pos // 2)

    def find(self, mass: np.ndarray) -> np.ndarray:
        """For each ``mass`` in [0, total), the leaf where the running sum of leaves passes it."""
        pos = np.ones(len(mass), np.int64)
        mass = np.asarray(mass, np.float64).copy()
        while pos[0] < self.leaves:
            left = 2 * pos
            left_mass = self.nodes[left]
            right = mass >= left_mass
            mass = np.where(right, mass - left_mass, mass)
            pos = np.where(right, left + 1, left)
        return pos - self.leaves


class PrioritizedSampler(_Base):
    """Prioritised experience replay (Schaul et al. 2016) as PHIL-TD3 uses it.

    P(i) = p_i^α / Σ_j p_j^α, drawn stratified over the batch; importance weights
    w_i = (N·P(i))^−β / max_batch w, with β annealed linearly to 1 over ``beta_steps`` updates.
    New entries get the largest priority seen so far, so each is replayed at least once soon; after each
    update the batch's entries get PHIL's priority (:func:`phil_priority`).
    """

    draws_after_each_update = True

    def __init__(self, capacity: int, alpha: float, beta: float, beta_steps: int, eps: float, adv_clip: float) -> None:
        super().__init__()
        self.tree = SumTree(capacity)
        self.alpha, self.beta, self.beta_steps, self.eps, self.adv_clip = alpha, beta, beta_steps, eps, adv_clip
        self.max_priority = 1.0

    def on_write(self, idx: np.ndarray, expert: np.ndarray) -> None:
        self.tree.set(idx, np.full(len(idx), self.max_priority**self.alpha))

    def sample_many(self, size: int, batch: int, count: int, rng: np.random.Generator,
                    step: int) -> tuple[np.ndarray, np.ndarray]:
        """Exact only for ``count`` = 1: the learner updates the priorities after every batch."""
        total = self.tree.total
        mass = (np.arange(batch) + rng.random((count, batch))) / batch * total
        idx = np.minimum(self.tree.find(mass.ravel()), size - 1).reshape(count, batch)
        prob = self.tree.get(idx) / total
        beta = linear_schedule(self.beta, 1.0, self.beta_steps, step)
        weight = (size * np.maximum(prob, 1e-12)) ** -beta
        return idx, (weight / weight.max(axis=1, keepdims=True)).astype(np.float32)

    def after_update(self, batch: Batch, result: UpdateResult) -> None:
        self.prioritize(batch.index, phil_priority(result.td_abs, result.advantage, batch.expert, self.adv_clip))

    def prioritize(self, idx: np.ndarray, priority: np.ndarray) -> None:
        """New priorities for entries ``idx`` (plus the floor ``eps``)."""
        priority = np.asarray(priority, np.float64) + self.eps
        self.max_priority = max(self.max_priority, float(priority.max()))
        self.tree.set(idx, priority**self.alpha)


def phil_priority(td_abs: np.ndarray, advantage: np.ndarray, expert: np.ndarray, clip: float) -> np.ndarray:
    """PHIL's priority: |δ_i|, plus exp(Q(s, a_h) − Q(s, a_agent)) on intervened samples.

    The exponent is clipped to ±``clip`` so one large Q gap cannot take the whole tree.
    """
    bonus = np.exp(np.clip(advantage, -clip, clip))
    return td_abs + np.where(expert, bonus, 0.0)


SAMPLERS: dict[str, Factory[Sampler]] = {
    "uniform": lambda section, capacity: UniformSampler(),
    "expert_share": lambda section, capacity: ExpertShareSampler(capacity, section.expert_share),
    "expert_only": lambda section, capacity: ExpertOnlySampler(capacity),
    "prioritized": lambda section, capacity: PrioritizedSampler(capacity, section.alpha, section.beta,
                                                                section.beta_steps, section.eps, section.adv_clip)}
"""Every sampler by the name ``protocol.methods.SAMPLERS`` gives it (with the config section it is made from)."""


def make_sampler(name: str, cfg: Config) -> Sampler:
    """The sampler a method names, sized by ``learner.buffer_size`` and tuned from its config section."""
    return build("sampler", SAMPLERS, methods.SAMPLERS, name, cfg)
