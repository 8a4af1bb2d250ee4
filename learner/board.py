"""The run's TensorBoard event files, written beside its JSONL logs by the learner, the run's bookkeeper.

``<run_dir>/tb/`` is the run's TensorBoard run: the learner's and the evaluator's scalars; beside them,
``tb/actor-<id>/`` for each logical actor and ``tb/expert-<id>/`` for each expert are runs of their own.
The tags are the same in every run directory, so ``tensorboard --logdir <study dir>`` lays a study's
runs side by side on one chart per tag, each run in one colour on the learner's and the evaluator's
charts. Every point's step is the learner's count of stored env steps when it was written (the x-axis
of the whole run); its wall time is when it was written.

- ``tb/``: ``learner/<name>`` for every value of the learner's metrics (loss, td_error, q_mean,
  updates_per_s, replay_fill, weight_version, expert_share, ...); ``eval/mean_return``,
  ``eval/std_return`` and ``eval/<outcome>_rate`` of each evaluation (``eval_final/...`` for the final
  one), ``eval/solved`` when it judged the task solved.
- ``actor-<id>``: ``actor/b_mean``, ``actor/b_max`` and ``actor/expert_share`` of the steps it sent in
  each interval of the learner's metrics (written with them), ``actor/<name>`` for its metrics
  (lambda, env_steps, ...); for each training episode ``episode/return``, ``episode/length``,
  ``episode/expert_share``, ``episode/handovers`` (runs of consecutive expert steps) and
  ``episode/<outcome>`` (1 if the episode ended so, else 0: smoothed, the outcome's rate).
- ``expert-<id>``: ``expert/answers`` and ``expert/interventions``; a person's backend adds
  ``operator/human_answers``, ``operator/takeovers``, ``operator/lease_ends_live`` (flights a live page
  lost by the lease), ``operator/lease_lapses``, ``operator/page_refused``, ``operator/page_dropped``,
  ``fallbacks/<source>``, ``control_ended/<why>``
  and ``latency/<name>_<percentile>_ms`` (request → answer, key → env, heartbeat gaps).

The writes come from the learner's loop and from Zenoh's threads (the roles' metrics): one lock
serialises them, as ``tensorboard.summary.Writer`` is not thread-safe.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
import threading
from pathlib import Path

import numpy as np
from tensorboard.summary import Writer

from protocol.bus import Clock, WallClock
from protocol.envs import OUTCOMES
from protocol.messages import SOURCES, EpisodeSummary, Metrics, TransitionChunk

log = logging.getLogger(__name__)

RUN = ""
"""The part of the learner's and the evaluator's scalars: ``tb/`` itself."""

AGENT = SOURCES.index("agent")

FLUSH_EVERY_S = 5.0
"""How often the event files are flushed (TensorBoard shows a live run this far behind at most)."""

EXPERT_GROUPS = (("wait_", "latency"), ("key_to_env_", "latency"), ("heartbeat_gap_", "latency"),
                 ("fallback_", "fallbacks"), ("ended_", "control_ended"))
"""An expert metric's name prefix → its tag group (the prefix kept where it names the latency)."""

EXPERT_OWN = ("answers", "interventions", "protocol_errors")

PART_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")
"""A role id that may name a part's directory (a Metrics message's id comes off the bus)."""


def expert_tag(name: str) -> str:
    """The tag of one value of an expert's metrics."""
    if name in EXPERT_OWN:
        return f"expert/{name}"
    for prefix, group in EXPERT_GROUPS:
        if name.startswith(prefix):
            return f"{group}/{name if group == 'latency' else name[len(prefix):]}"
    return f"operator/{name}"


ROLE_TAGS = {"actor": lambda name: f"actor/{name}", "expert": expert_tag}
"""The roles whose metrics messages the board writes, each with its values' tags."""


@dataclasses.dataclass
class StepsSeen:
    """What one actor's stored steps showed since the learner's last metrics record."""

    steps: int = 0
    b_sum: float = 0.0
    b_max: float = 0.0
    expert: int = 0

    def add(self, chunk: TransitionChunk) -> None:
        self.steps += len(chunk)
        self.b_sum += float(chunk.b.sum())
        self.b_max = max(self.b_max, float(chunk.b.max()))
        self.expert += int(np.count_nonzero(chunk.source != AGENT))

    def scalars(self) -> dict[str, float]:
        return {"actor/b_mean": self.b_sum / self.steps, "actor/b_max": self.b_max,
                "actor/expert_share": self.expert / self.steps}


class RunBoard:
    """The TensorBoard writers of one run's parts (:data:`RUN`, ``actor-<id>``, ``expert-<id>``), created as
    each part first reports."""

    def __init__(self, root: Path, clock: Clock | None = None) -> None:
        """``clock``: the points' wall times and the flushes' cadence (default the machine's)."""
        self.root, self.clock = root, clock or WallClock()
        self.writers: dict[str, Writer] = {}
        self.env_steps: int | None = None
        self.lock = threading.Lock()
        self.steps_seen: dict[int, StepsSeen] = {}
        self.refused: set[tuple[str, str]] = set()
        self.flushed = self.clock.now()

    def _scalars(self, part: str, values: dict[str, float], step: int) -> None:
        """Write ``values`` (tag → value) to ``part``'s run; non-finite values (λ = ∞) are left out."""
        with self.lock:
            writer = self.writers.get(part)
            if writer is None:
                writer = self.writers[part] = Writer(str(self.root / part) if part else str(self.root))
            wall = self.clock.wall()
            for tag, value in values.items():
                if math.isfinite(value) and abs(value) < 1e30:
                    writer.add_scalar(tag, value, step, wall_time=wall)

    def learner(self, values: dict[str, float]) -> None:
        """One record of the learner's metrics (``env_steps`` among them); flushes every part's events
        every :data:`FLUSH_EVERY_S`."""
        self.env_steps = int(values["env_steps"])
        self._scalars(RUN, {f"learner/{k}": float(v) for k, v in values.items()}, self.env_steps)
        for actor_id, seen in self.steps_seen.items():
            self._scalars(f"actor-{actor_id}", seen.scalars(), self.env_steps)
        self.steps_seen.clear()
        if self.clock.now() - self.flushed >= FLUSH_EVERY_S:
            self.flush()

    def chunk(self, chunk: TransitionChunk) -> None:
        """A stored chunk: its actor's b and who acted, counted until the learner's next metrics record."""
        self.steps_seen.setdefault(chunk.actor_id, StepsSeen()).add(chunk)

    def episode(self, msg: EpisodeSummary, env_steps: int) -> None:
        """A training episode, logged once."""
        values = {"episode/return": msg.ret, "episode/length": float(msg.length),
                  "episode/expert_share": msg.expert_steps / msg.length, "episode/handovers": float(msg.handovers)}
        values.update({f"episode/{outcome}": float(msg.outcome == outcome) for outcome in OUTCOMES})
        self._scalars(f"actor-{msg.actor_id}", values, env_steps)

    def evaluation(self, record: dict, solved: bool) -> None:
        """An evaluation as ``evals.jsonl`` logs it (:func:`learner.progress.eval_record`)."""
        group = "eval_final" if record["final"] else "eval"
        values = {f"{group}/mean_return": record["mean_return"], f"{group}/std_return": record["std_return"]}
        values.update({f"{group}/{k}_rate": v / record["episodes"] for k, v in record["outcomes"].items()})
        if solved:
            values["eval/solved"] = 1.0
        self._scalars(RUN, values, record["env_steps"])

    def role_metrics(self, msg: Metrics) -> None:
        """Another role's metrics message (the learner's own come through :meth:`learner`), at the learner's
        last step (none before the learner's first record); one whose id cannot name a directory
        is dropped (logged once per role and id)."""
        tag = ROLE_TAGS.get(msg.role)
        if tag is None or self.env_steps is None:
            return
        if not PART_ID.fullmatch(msg.id):
            if (msg.role, msg.id) not in self.refused:
                self.refused.add((msg.role, msg.id))
                log.warning("tensorboard: %s metrics with id %r dropped (not a name)", msg.role, msg.id)
            return
        self._scalars(f"{msg.role}-{msg.id}", {tag(k): v for k, v in msg.values.items()}, self.env_steps)

    def flush(self) -> None:
        with self.lock:
            for writer in self.writers.values():
                writer.flush()
            self.flushed = self.clock.now()

    def close(self) -> None:
        with self.lock:
            for writer in self.writers.values():
                writer.close()
            self.writers.clear()
