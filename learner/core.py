"""The learner without transport: chunks in, updates, weights and credits out, state to keep.

One transition's way through it: :meth:`LearnerCore.ingest` checks the chunk against the env, lets the
actor's ledger drop a duplicate, and writes the rows into the replay (eq. 4); :meth:`train` draws
weighted batches (eq. 5), runs the DDQN update on the loss of eq. 6 and hands each update's result to
the sampler (a prioritised one takes new priorities from it); :meth:`weights` exports the parameters the actors run.
"""

from __future__ import annotations

import copy
import logging
from collections import Counter
from collections.abc import Container

import numpy as np
import torch

from learner.accounting import ActorLedger
from learner.ddqn import DDQN
from learner.guidance_data import read_guidance
from learner.imitation import ImitationPolicy
from learner.rate_limiter import RateLimiter
from learner.replay import AGENT, Batch, ReplayBuffer
from learner.state import load_object_state, object_state
from learner.trust import ExpertTrust
from protocol.config import Config
from protocol.envs import env_facts
from protocol.messages import SOURCES, Credits, PolicyWeights, TransitionChunk
from protocol.schedule import optional_decay

OBJECTIVES: dict[str, type[DDQN] | type[ImitationPolicy]] = {"td": DDQN, "imitation": ImitationPolicy}
"""The update of each ``protocol.methods.OBJECTIVES`` name; each has ``from_config``, ``update``, ``updates``,
``online`` and its state."""
log = logging.getLogger(__name__)


class LearnerCore:
    """DDQN (or the imitation policy: ``self.ddqn`` is the method's objective), replay, rate limiter and
    per-actor ledgers of one run, importable and testable without Zenoh.

    A run with a demonstration (``Config.demonstration``) starts learning once the replay holds all of
    it: the pre-training updates are due at once then, and the replay ratio counts from there."""

    def __init__(self, cfg: Config, obs_dim: int, n_actions: int) -> None:
        self.cfg, self.obs_dim, self.n_actions = cfg, obs_dim, n_actions
        self.method = cfg.method
        L = cfg.learner
        self.ddqn = OBJECTIVES[self.method.objective].from_config(cfg, obs_dim, n_actions)
        self.reference_rows = isinstance(self.ddqn, DDQN) and self.ddqn.churn_weight > 0
        self.replay = ReplayBuffer.for_run(cfg, obs_dim)
        self.pretrain_updates, self.learning_starts = cfg.demonstration[1], cfg.learning_starts
        self.limiter = RateLimiter(L.updates_per_insert, self.learning_starts, L.tolerance)
        self.rng = np.random.default_rng(cfg.run.seed)
        self.ledgers = {i: ActorLedger() for i in range(cfg.logical_actors)}
        self.version = 0
        self.final = False
        self.steps_by_source: Counter[str] = Counter()
        self.preloaded_expert_rows = 0
        self.pretrained = 0
        self.content_errors = 0
        self.policy_lag = 0.0
        self.last_stats: dict[str, float] = {}
        imitation = cfg.imitation
        self.trust = ExpertTrust(imitation.trust_horizon, imitation.q_filter, imitation.filter_below)

    # --- in -----------------------------------------------------------------------------------

    def chunk_problem(self, chunk: TransitionChunk) -> str | None:
        """What makes a well-formed chunk unusable here (it is then dropped and counted, never acked)."""
        if chunk.actor_id not in self.ledgers:
            return f"unknown actor {chunk.actor_id}"
        return self._env_problem(chunk)

    def _env_problem(self, chunk: TransitionChunk) -> str | None:
        if chunk.obs.shape[1] != self.obs_dim:
            return f"observations of width {chunk.obs.shape[1]}, env has {self.obs_dim}"
        if max(int(chunk.action.max()), int(chunk.agent_action.max())) >= self.n_actions:
            return f"action index beyond the env's {self.n_actions} actions"
        return None

    def ingest(self, chunk: TransitionChunk) -> bool:
        """Store a new chunk; False for a duplicate. Raises ValueError for an unusable one."""
        problem = self.chunk_problem(chunk)
        if problem is not None:
            self.content_errors += 1
            raise ValueError(f"chunk {chunk.seq} of actor {chunk.actor_id}: {problem}")
        if not self.ledgers[chunk.actor_id].accept(chunk.seq, len(chunk)):
            return False
        self.replay.add(chunk)
        for code, count in zip(*np.unique(chunk.source, return_counts=True)):
            self.steps_by_source[SOURCES[code]] += int(count)
        self.policy_lag = float(np.mean(self.version - chunk.policy_version))
        return True

    @classmethod
    def for_run(cls, cfg: Config) -> LearnerCore:
        """The core of a run of ``cfg``'s env, with the expert rows of its guidance datasets preloaded."""
        env = env_facts(cfg.run.env_id)
        core = cls(cfg, env.obs_dim, env.n_actions)
        for chunk in read_guidance(cfg.run.guidance):
            core.preload(chunk)
        if cfg.run.guidance:
            log.info("preloaded %d expert rows from %s", core.preloaded_expert_rows, ", ".join(cfg.run.guidance))
        return core

    def preload(self, chunk: TransitionChunk) -> None:
        """Store the expert rows of an earlier run (a guidance dataset) before any actor's; they count
        as ``preloaded_expert_rows``, not as env steps or steps by source. Raises ValueError for rows
        this env cannot use or rows of the agent."""
        problem = self._env_problem(chunk) or ("rows of the agent" if np.any(chunk.source == AGENT) else None)
        if problem is not None:
            raise ValueError(f"guidance chunk {chunk.seq} of actor {chunk.actor_id}: {problem}")
        self.replay.add(chunk, preloaded=True)
        self.preloaded_expert_rows += len(chunk)

    # --- work ---------------------------------------------------------------------------------

    def _pretrain_left(self) -> int:
        """Pre-training updates still to run (DQfD's, or ``bc``'s whole training): due at once when the
        replay first holds the rows learning starts at (the demonstration, or preloaded guidance)."""
        started = self.pretrained > 0 or self.replay.size >= self.learning_starts
        return self.pretrain_updates - self.pretrained if started else 0

    def updates_due(self) -> int:
        """Pre-training left, then what the rate limiter allows: it counts only the updates after the
        pre-training, so the replay ratio of the run's own steps is the configured one."""
        return self._pretrain_left() + self.limiter.updates_due(self.replay.inserted, self.ddqn.updates - self.pretrained)

    def train(self, updates: int | None = None) -> int:
        """Run up to ``updates`` updates (None: all that are due), never beyond what the rate limiter
        allows; returns how many ran.

        The pass's batches are drawn in one sampling call (exact: the buffer does not change within a
        pass), one by one where the sampler's draws depend on each update; with ``learner.churn_weight``
        each with its reference rows. Every
        ``learner.weights_every`` updates the weight version goes up: new weights are due."""
        L = self.cfg.learner
        due, pretrain = self.updates_due(), self._pretrain_left()
        ran = due if updates is None else min(updates, due)
        self.pretrained += min(ran, pretrain)
        sampler = self.replay.sampler
        per_draw = 1 if sampler.draws_after_each_update else max(ran, 1)
        for start in range(ran):
            if start % per_draw == 0:
                self.replay.scale_expert_share(self.expert_scale())
                batches = iter(self.replay.sample_many(L.batch_size, min(per_draw, ran - start), self.rng,
                                                       self.ddqn.updates, self.reference_rows))
            batch = next(batches)
            result = self.ddqn.update(batch)
            sampler.after_update(batch, result)
            self._weigh_trust(batch, result.stats)
            self.last_stats = {**result.stats, "td_error": float(result.td_abs.mean()), "expert_trust": self.trust.value}
            if self.ddqn.updates % L.weights_every == 0:
                self.version += 1
        return ran

    def _weigh_trust(self, batch: Batch, stats: dict[str, float]) -> None:
        """The update's Q-filter verdicts into the trust; the filter comes on from the next update if the
        trust fell below ``imitation.filter_below`` with them."""
        if "expert_pass" not in stats:
            return
        rows = int(np.count_nonzero(batch.expert))
        engaged = self.trust.observe(round(stats["expert_pass"] * rows), rows, self.ddqn.updates)
        if engaged and isinstance(self.ddqn, DDQN):
            self.ddqn.q_filter = True
            log.info("the trust in the expert fell to %.3f (below imitation.filter_below = %s) at update %d: "
                     "the Q-filter is on for the rest of the run", self.trust.value, self.trust.engage_below,
                     self.ddqn.updates)

    def expert_scale(self) -> float:
        """What multiplies ``udwer``'s expert share h at the next draw: the trust in the expert while the
        Q-filter is on (``imitation.q_filter``, or since the trust fell below ``imitation.filter_below``;
        else 1), times the share's linear decay from 1 to ``udwer.share_end_ratio``
        over ``udwer.share_decay_updates`` updates (0: none) that begins after ``udwer.share_decay_start``."""
        U = self.cfg.udwer
        held = max(0, self.ddqn.updates - U.share_decay_start)
        decay = optional_decay(1.0, U.share_end_ratio, U.share_decay_updates, held)
        return decay * (self.trust.value if self.trust.filtering else 1.0)

    # --- out ----------------------------------------------------------------------------------

    def weights(self) -> PolicyWeights:
        """The weights of the current version (final once :meth:`conclude` was called)."""
        return PolicyWeights(version=self.version, env_steps=self.replay.inserted, updates=self.ddqn.updates,
                             dropout=self.cfg.network.dropout, params=self.ddqn.online.export(), final=self.final,
                             layer_norm=self.cfg.network.layer_norm)

    def conclude(self) -> None:
        """Training is over: the weights as they are become the final version, one past every version
        published so far."""
        if not self.final:
            self.final = True
            self.version += 1

    def continue_versions(self, logged_version: int) -> None:
        """A recovered learner goes past every version it may have published (``logged_version``, from
        its log) and its checkpoint's: an actor never sees one version number twice."""
        self.version = max(self.version, logged_version) + 1

    def credits(self, running: list[int], episodes_logged: dict[int, int],
                final_logged: Container[int] = ()) -> list[Credits]:
        """Share the rate limiter's slack among the ``running`` actors; each may also run the n − 1 steps
        whose transitions wait in its n-step window (not stored yet, never flushed while it waits).
        ``episodes_logged``: per actor, how many of its episode summaries are logged, contiguous;
        ``final_logged``: the actors whose final status is logged."""
        slack = max(0, self.limiter.insert_allowance(self.ddqn.updates - self.pretrained) - self.replay.inserted)
        share = -(-slack // max(len(running), 1))
        window = self.cfg.learner.n_step - 1
        return [Credits(actor_id=i, allowed_steps=ledger.stored + share + window, acked_seq=ledger.contiguous,
                        acked_episodes=episodes_logged.get(i, 0), final_status=i in final_logged)
                for i, ledger in self.ledgers.items()]

    @property
    def expert_steps(self) -> int:
        return sum(n for source, n in self.steps_by_source.items() if source != "agent")

    # --- state --------------------------------------------------------------------------------

    def state_dict(self) -> dict:
        """A snapshot of everything a restarted learner needs to continue exactly: networks, optimiser,
        replay with its weighting sums and sampler state, ledgers, counters, numpy's and torch's RNGs (the
        dropout masks' generator is part of the DDQN's own state)."""
        return {"networks": copy.deepcopy(self.ddqn.state_dict()), "torch_rng": torch.get_rng_state(),
                "replay": self.replay.state_dict(),
                "ledgers": {i: object_state(ledger) for i, ledger in self.ledgers.items()},
                "rng": self.rng.bit_generator.state, "version": self.version,
                "steps_by_source": dict(self.steps_by_source), "content_errors": self.content_errors,
                "preloaded_expert_rows": self.preloaded_expert_rows, "pretrained": self.pretrained,
                "trust": object_state(self.trust)}

    def load_state_dict(self, state: dict) -> None:
        self.ddqn.load_state_dict(state["networks"])
        torch.set_rng_state(state["torch_rng"])
        self.replay.load_state_dict(state["replay"])
        for i, ledger_state in state["ledgers"].items():
            load_object_state(self.ledgers[int(i)], ledger_state)
        self.rng.bit_generator.state = state["rng"]
        self.version = state["version"]
        self.steps_by_source = Counter(state["steps_by_source"])
        self.content_errors = state["content_errors"]
        self.preloaded_expert_rows = state["preloaded_expert_rows"]
        self.pretrained = state["pretrained"]
        load_object_state(self.trust, state["trust"])
        if isinstance(self.ddqn, DDQN):
            self.ddqn.q_filter = self.trust.filtering
