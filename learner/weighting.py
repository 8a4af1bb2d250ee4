"""Per-sample loss weights over the replay buffer (eq. 5) and the variants compared against it.

Every strategy sees each entry once when it is written and once when it is overwritten, keeping its
sums incremental (O(1) per insert), and returns for a sampled batch the weights ω_i scaled by
N = n_m + n_h, so that they average 1 over the whole buffer and the loss of eq. 6 keeps the scale
of plain DDQN. The machine set D_m is the entries the agent acted in, D_h (the paper's "human" set)
the expert's: entries whose stored ``source`` is not the agent, which is eq. 5's b ≥ λ under a fixed λ.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from learner.registry import Factory, build
from protocol import methods
from protocol.config import Config

B_FLOOR = 1e-8


class Weighting(Protocol):
    expert_scale: float
    """What scales the expert share now, 0-1 (``ReplayBuffer.scale_expert_share``: the learner's trust in the
    expert times the share's decay); a weighting with an expert share gives the expert that share times it."""

    def insert(self, b: np.ndarray, expert: np.ndarray) -> None:
        """Entries (b, expert) were written to the buffer."""

    def remove(self, b: np.ndarray, expert: np.ndarray) -> None:
        """Entries (b, expert) were overwritten."""

    def weights(self, b: np.ndarray, expert: np.ndarray) -> np.ndarray:
        """N · ω_i for the sampled entries: one batch, or one batch per row of 2-D arrays."""


def floored(b: np.ndarray) -> np.ndarray:
    """b in float64, floored at ``B_FLOOR`` so that b⁻¹ and log b stay finite."""
    return np.maximum(b.astype(np.float64), B_FLOOR)


class _Sums:
    """n_m and n_h, and where a weighting names a ``term``, Σ_{D_m} term(b) (``machine_sum``), each kept
    incrementally as entries are written and overwritten."""

    term: np.ufunc | None = None
    term_positive = False
    """Every term is > 0 (b⁻¹), so float round-off in the removals must not take the sum below 0."""

    def __init__(self) -> None:
        self.n_m = 0
        self.n_h = 0
        self.machine_sum = 0.0
        self.expert_scale = 1.0

    def insert(self, b: np.ndarray, expert: np.ndarray) -> None:
        self._count(b, expert, +1)

    def remove(self, b: np.ndarray, expert: np.ndarray) -> None:
        self._count(b, expert, -1)

    def _count(self, b: np.ndarray, expert: np.ndarray, sign: int) -> None:
        n_h = int(np.count_nonzero(expert))
        self.n_h += sign * n_h
        self.n_m += sign * (len(expert) - n_h)
        if self.term is not None:
            self.machine_sum += sign * float(np.sum(self.term(floored(b[~expert]))))
            if self.term_positive:
                self.machine_sum = max(self.machine_sum, 0.0)


class UniformWeighting(_Sums):
    """ω_i = 1/N for every entry: plain experience replay ("equal sampling" HIRL, and DDQN)."""

    def weights(self, b: np.ndarray, expert: np.ndarray) -> np.ndarray:
        return np.ones(b.shape, np.float32)


class Eq5Weighting(_Sums):
    """Eq. 5 as its proof reads it::

        ω_i = (b_i⁻¹ / Σ_{j∈D_m} b_j⁻¹) · n_m / (n_m + n_h)    for i ∈ D_m
        ω_i = 1 / (n_m + n_h)                                for i ∈ D_h

    so Σ ω = 1. Σ_{D_m} b⁻¹ is kept incrementally; b is floored at 1e-8 so b⁻¹ stays finite.
    """

    term = np.reciprocal
    term_positive = True

    def weights(self, b: np.ndarray, expert: np.ndarray) -> np.ndarray:
        machine = self.term(floored(b)) / max(self.machine_sum, B_FLOOR) * self.n_m
        return np.where(expert, 1.0, machine).astype(np.float32)


class UdwerWeighting(_Sums):
    """The variant of eq. 5 that keeps its intent without its heavy tail (our default, ``udwer``).

    Eq. 5's b⁻¹ lets a few near-zero-b entries take a whole batch. Here:

    - machine entry i gets r_i = clip((b_i / ḡ)^(−α), 1/c, c), with ḡ the geometric mean of b over
      D_m (kept incrementally as Σ log b): lower weight for higher uncertainty, as eq. 5 asks, but
      bounded to a factor c either way of the typical entry;
    - the expert set D_h gets at least a share ``h``·T of the total weight (eq. 5 gives it exactly
      n_h/N, which is tiny when the expert acts rarely), T the scale of the share: the trust in the
      expert (1 unless the Q-filter is on: ``imitation.q_filter``, ``imitation.filter_below``) times the share's decay (1 unless
      ``udwer.share_decay_updates``): each expert entry weighs H = max(h·T, n_h/N) · N / n_h; machine entries
      share the rest in proportion to r_i.

    Σ r over D_m has no O(1) update once r is clipped, so the r_i of a batch are normalised by
    their mean over the batch's machine rows (each batch its own, when several come as rows):
    N·ω_i = r_i / mean_batch(r) · (1 − H·n_h/N) · N / n_m.
    Over a uniformly sampled batch the expert rows then carry share max(h, n_h/N) of the weight in
    expectation, and exactly so when the batch is the whole buffer.
    """

    term = np.log

    def __init__(self, alpha: float, clip: float, expert_share: float) -> None:
        super().__init__()
        self.alpha, self.clip, self.expert_share = alpha, clip, expert_share

    def weights(self, b: np.ndarray, expert: np.ndarray) -> np.ndarray:
        n = self.n_m + self.n_h
        share = max(self.expert_share * self.expert_scale, self.n_h / n) if self.n_h else 0.0
        mean_log = self.machine_sum / self.n_m if self.n_m else 0.0
        log_ratio = -self.alpha * (self.term(floored(b)) - mean_log)
        bound = math.log(self.clip)
        r = np.exp(np.clip(log_ratio, -bound, bound))
        machine_rows = ~expert
        n_machine = np.count_nonzero(machine_rows, axis=-1, keepdims=True)
        r_sum = np.sum(r, axis=-1, keepdims=True, where=machine_rows)
        r = r * np.divide(n_machine, r_sum, out=np.ones_like(r_sum), where=n_machine > 0)
        machine = r * (1.0 - share) * n / max(self.n_m, 1)
        expert_w = share * n / max(self.n_h, 1)
        return np.where(expert, expert_w, machine).astype(np.float32)


WEIGHTINGS: dict[str, Factory[Weighting]] = {
    "uniform": lambda section, capacity: UniformWeighting(), "eq5": lambda section, capacity: Eq5Weighting(),
    "udwer": lambda section, capacity: UdwerWeighting(section.alpha, section.clip, section.expert_share)}
"""Every weighting by the name ``protocol.methods.WEIGHTINGS`` gives it (with the config section it is made from)."""


def make_weighting(name: str, cfg: Config) -> Weighting:
    """The weighting a method names, tuned from its config section."""
    return build("weighting", WEIGHTINGS, methods.WEIGHTINGS, name, cfg)
