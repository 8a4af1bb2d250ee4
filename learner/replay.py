"""Preallocated replay ring buffer: one column per field of a transition (``TRANSITION_COLUMNS``)."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from learner.sampling import Sampler, UniformSampler, make_sampler, uniform_draw
from learner.state import load_object_state, object_state
from learner.weighting import Weighting, make_weighting
from protocol.config import Config
from protocol.messages import SOURCES, TRANSITION_COLUMNS, Columns, TransitionChunk


@dataclasses.dataclass
class Batch(Columns):
    """A sampled batch: every transition column, ``expert`` (source is not the agent), the loss weights N·ω_i
    and the buffer indices; with ``reference_obs`` also the observations of as many rows drawn uniformly
    apart from it (the churn term's reference batch, ``learner.churn_weight``)."""

    expert: np.ndarray
    weight: np.ndarray
    index: np.ndarray
    reference_obs: np.ndarray | None = None


AGENT = SOURCES.index("agent")
log = logging.getLogger(__name__)


class ReplayBuffer:
    """Ring buffer of ``capacity`` transitions; ``weighting`` and ``sampler`` see every write.

    A batch's loss weights are the weighting's N·ω_i (eq. 5 and variants) times the sampler's
    importance weights (1 for uniform sampling). A truncated transition is not terminated, so its
    target bootstraps through the time limit and stops only at a true terminal state.

    The expert's rows are protected: once the ring is full it writes over the agent's rows only, passing
    over the expert's, while the expert's number fewer than ``protected_expert_rows`` (and the agent's
    leave room for the chunk); from there on it writes over each row in turn until they are fewer again.
    The expert's rows of a long run (nearly all in its first steps) then survive the ring. With 0 it is a
    plain ring, the oldest row overwritten whatever its source. Each write still names the entries it
    overwrites, so the weighting's sums and the sampler's sets stay exact.
    """

    def __init__(self, capacity: int, obs_dim: int, weighting: Weighting, sampler: Sampler | None = None,
                 protected_expert_rows: int = 0) -> None:
        self.capacity = capacity
        self.weighting = weighting
        self.sampler = sampler or UniformSampler()
        self.protected_expert_rows = protected_expert_rows
        self.columns = {name: np.zeros((capacity, obs_dim) if spec.ndim == 2 else capacity, spec.dtype)
                        for name, spec in TRANSITION_COLUMNS.items()}
        self.expert = np.zeros(capacity, bool)
        self.cursor = 0
        self.size = 0
        self.inserted = 0
        self.expert_rows = 0
        self.expert_rows_lost = 0
        self._said: set[str] = set()

    def add(self, chunk: TransitionChunk, preloaded: bool = False) -> None:
        """Write a chunk's rows; ``preloaded`` rows (a guidance dataset) are not env steps of this run, so
        they do not count in ``inserted`` (which paces the rate limiter and reports env steps)."""
        n = len(chunk)
        if n > self.capacity:
            raise ValueError(f"chunk of {n} rows exceeds buffer capacity {self.capacity}")
        idx = self._slots(n)
        overwritten = idx[idx < self.size]
        lost = 0
        if overwritten.size:
            lost = int(np.count_nonzero(self.expert[overwritten]))
            self.weighting.remove(self.columns["b"][overwritten], self.expert[overwritten])
        for name, column in self.columns.items():
            column[idx] = getattr(chunk, name)
        self.expert[idx] = chunk.source != AGENT
        self.weighting.insert(chunk.b, self.expert[idx])
        self.sampler.on_write(idx, self.expert[idx])
        self.expert_rows += int(np.count_nonzero(self.expert[idx])) - lost
        self.expert_rows_lost += lost
        self.cursor = int((idx[-1] + 1) % self.capacity)
        self.size += n - overwritten.size
        self.inserted += 0 if preloaded else n

    def _slots(self, n: int) -> np.ndarray:
        """Where the next ``n`` rows go: the first ``n`` writable entries from the cursor on, in ring order."""
        if not 0 < self.expert_rows < self.protected_expert_rows or self.capacity - self.expert_rows < n:
            pos = (self.cursor + np.arange(n)) % self.capacity
            if self.protected_expert_rows and self.expert_rows and self.expert[pos[pos < self.size]].any():
                self._say("bound", "replay: the expert's rows (%d) reached the protected bound (%d); the ring writes "
                          "over them too while they are as many", self.expert_rows, self.protected_expert_rows)
            return pos
        span = 2 * n
        while True:
            pos = (self.cursor + np.arange(min(span, self.capacity))) % self.capacity
            writable = pos[(pos >= self.size) | ~self.expert[pos]]
            if len(writable) >= n:
                if (writable[n - 1] - self.cursor) % self.capacity >= n:
                    self._say("protect", "replay: the ring is full; it passes over the expert's %d rows and writes "
                              "over the agent's (protected up to %d expert rows)", self.expert_rows,
                              self.protected_expert_rows)
                return writable[:n]
            span *= 8

    def _say(self, event: str, message: str, *args: object) -> None:
        """Log ``message`` the first time ``event`` happens to this replay."""
        if event not in self._said:
            self._said.add(event)
            log.info(message, *args)

    def sample(self, batch_size: int, rng: np.random.Generator, step: int = 0, reference: bool = False) -> Batch:
        return self.sample_many(batch_size, 1, rng, step, reference)[0]

    def sample_many(self, batch_size: int, count: int, rng: np.random.Generator, step: int = 0,
                    reference: bool = False) -> list[Batch]:
        """``count`` batches drawn in one call (one gather per column); the buffer must not change while
        they are used, and a prioritised sampler wants ``count`` = 1 (its priorities change per batch).
        With ``reference`` each batch also gets ``reference_obs``: ``batch_size`` rows drawn uniformly from
        the held rows, whatever the sampler (after its draw, from the same ``rng``)."""
        idx, importance = self.sampler.sample_many(self.size, batch_size, count, rng, step)
        expert = self.expert[idx]
        b = self.columns["b"][idx]
        weight = self.weighting.weights(b, expert) * importance
        fields = {name: column[idx] for name, column in self.columns.items()}
        fields.update(expert=expert, weight=weight, index=idx)
        if reference:
            fields["reference_obs"] = self.columns["obs"][uniform_draw(self.size, batch_size, count, rng)[0]]
        return [Batch(**{name: value[j] for name, value in fields.items()}) for j in range(count)]

    def state_dict(self) -> dict:
        """The rows held (not the empty rest of the capacity), the ring's position, the expert's rows it
        has overwritten, the weighting's sums and the sampler's state."""
        held = slice(0, self.size)
        return {"columns": {name: column[held].copy() for name, column in self.columns.items()},
                "expert": self.expert[held].copy(), "cursor": self.cursor, "size": self.size, "inserted": self.inserted,
                "expert_rows_lost": self.expert_rows_lost,
                "weighting": object_state(self.weighting), "sampler": object_state(self.sampler)}

    def load_state_dict(self, state: dict) -> None:
        size = int(state["size"])
        for name, column in self.columns.items():
            column[:size] = state["columns"][name]
        self.expert[:size] = state["expert"]
        self.cursor, self.size, self.inserted = int(state["cursor"]), size, int(state["inserted"])
        self.expert_rows = int(np.count_nonzero(self.expert[:size]))
        self.expert_rows_lost = int(state["expert_rows_lost"])
        load_object_state(self.weighting, state["weighting"])
        load_object_state(self.sampler, state["sampler"])

    @classmethod
    def for_run(cls, cfg: Config, obs_dim: int) -> ReplayBuffer:
        """A run's replay: ``learner.buffer_size`` rows, with the weighting and sampler its method names."""
        method, L = cfg.method, cfg.learner
        return cls(L.buffer_size, obs_dim, make_weighting(method.weighting, cfg), make_sampler(method.sampler, cfg),
                   int(L.protected_expert_share * L.buffer_size))

    def scale_expert_share(self, scale: float) -> None:
        """``scale`` (the learner's trust in the expert times the share's decay, ``LearnerCore.expert_scale``)
        now multiplies the expert share that the weighting and the sampler give the expert's rows."""
        self.weighting.expert_scale = self.sampler.expert_scale = scale

    @property
    def expert_fraction(self) -> float:
        return self.expert_rows / self.size if self.size else 0.0

    def figures(self) -> dict[str, int]:
        """Rows held of the capacity, the expert's among them, the expert's the ring overwrote, and the bound
        of the protected (0: none)."""
        return {"capacity": self.capacity, "rows": self.size, "expert_rows": self.expert_rows,
                "expert_rows_lost": self.expert_rows_lost, "protected_expert_rows": self.protected_expert_rows}

    def repeated_rows(self) -> int:
        """Rows of the buffer equal in every column to another row: a transition stored twice."""
        if not self.size:
            return 0
        parts = [np.ascontiguousarray(column[: self.size]).reshape(self.size, -1).view(np.uint8)
                 for column in self.columns.values()]
        rows = np.ascontiguousarray(np.concatenate(parts, axis=1))
        keys = rows.view(np.dtype((np.void, rows.shape[1]))).ravel()
        return int(self.size - np.unique(keys).size)
