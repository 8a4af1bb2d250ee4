"""The envs of one actor process as lanes, without transport: each lane is one logical actor (its own
id, ActorCore, n-step window, outbox and journal, credits, share of the budgets), and all the lanes
that may step decide from one batched MC-dropout pass.

Process p of ``run.actors`` hosts the logical actors ``cfg.lane_ids(p)``; the learner keeps its books
per logical actor and cannot tell lanes of one process from actors of their own. One iteration
(:func:`step_ready`): the lanes with steps left and a credit for their next step stack their
observations, ``mc_q_values_batch`` runs N·(M+1) rows in one forward, eq. 2's proposals and eq. 1's b
are computed for all of them at once, and each lane decides from its own, steps its env and hands its
transitions (and a finished episode's summary) to its outbox. A lane without a credit is skipped; the
process waits only when no lane may step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import gymnasium as gym
import numpy as np

from actors.core import ActorCore, agent_proposals
from actors.journal import ActorProgress
from actors.outbox import Outbox
from protocol.config import Config
from protocol.messages import ActorStatus, EpisodeSummary

if TYPE_CHECKING:
    from actors.operator_link import OperatorLink


def budget_steps(cfg: Config, actor_id: int) -> int:
    """Logical actor ``actor_id``'s share of the run's steps (``Config.step_budget``) split over every lane."""
    n, steps = cfg.logical_actors, cfg.step_budget
    return steps // n + (1 if actor_id < steps % n else 0)


class Lane:
    """One env and the logical actor that steps it. ``link`` (a person's page, one lane per process)
    is shown every step."""

    def __init__(self, cfg: Config, core: ActorCore, env: gym.Env, outbox: Outbox,
                 link: OperatorLink | None = None) -> None:
        self.core, self.env, self.outbox, self.link = core, env, outbox, link
        self.actor_id = core.actor_id
        self.budget_steps = budget_steps(cfg, self.actor_id)
        self.aborted = 0
        self.obs: np.ndarray

    @property
    def active(self) -> bool:
        return self.core.steps < self.budget_steps

    def start(self) -> str | None:
        """Take up an earlier incarnation's journal (the episode it was in when it died is aborted),
        then reset the env with a seed of the lane's generator. Returns what was resumed, for the log."""
        progress = self.outbox.restore()
        resumed = None
        if progress is not None:
            cut = progress.episode_length > 0
            self.core.resume(progress.steps, progress.episodes + cut, progress.episodes - progress.aborted,
                             progress.expert_steps, progress.handovers, progress.watched, progress.expert_budget_used,
                             progress.person_steps, progress.person_handovers)
            self.aborted = progress.aborted + cut
            resumed = (f"actor {self.actor_id} resumes at {progress.steps} env steps, chunk {self.outbox.next_seq} "
                       f"({len(self.outbox.unacked)} unacknowledged, {len(self.outbox.rows)} rows to chunk, "
                       f"{len(self.outbox.summaries.pending)} episode summaries unacknowledged)"
                       + ("; its episode in progress is aborted" if cut else ""))
        self.obs, _ = self.env.reset(seed=int(self.core.rng.integers(2**31)))
        return resumed

    def progress(self, episode_over: bool = False) -> ActorProgress:
        core = self.core
        return ActorProgress(core.steps, core.episodes, core.expert_steps, core.handovers, core.watched,
                             core.control.used, 0 if episode_over else core.ep_len, self.aborted, core.person_steps,
                             core.person_handovers)

    def step(self, agent_action: int, b: float) -> EpisodeSummary | None:
        """Decide from this lane's proposal and b of the batched pass, step the env, queue what the step
        formed."""
        core, obs = self.core, self.obs
        episode, t = core.episodes, core.ep_len
        decision = core.decide(obs, agent_action, b)
        next_obs, reward, terminated, truncated, _ = self.env.step(decision.action)
        rows, summary = core.observe(obs, decision, float(reward), next_obs, terminated, truncated)
        self.outbox.add(rows, self.progress())
        if self.link is not None:
            self.link.publish(episode, t + 1, next_obs, decision.b, core.lam, decision.source, decision.action,
                              float(reward), summary.ret if summary is not None else core.ep_return)
        self.obs = next_obs
        if summary is not None:
            self.outbox.add_summary(summary)
            self.obs, _ = self.env.reset()
        return summary

    def finish(self, episode_over: bool) -> None:
        """Chunk what waits in the n-step window and every pending row (the lane stops here);
        ``episode_over``: its episode in progress ends with the run, it is not aborted."""
        self.outbox.add(self.core.flush(self.obs), self.progress(episode_over))
        self.outbox.flush()

    def status(self, done: bool, expert_timeouts: int) -> ActorStatus:
        core, outbox = self.core, self.outbox
        return ActorStatus(actor_id=self.actor_id, env_steps=core.steps, episodes=core.episodes,
                           chunks_sent=outbox.chunks_sent, transitions_sent=outbox.transitions_sent,
                           resent_chunks=outbox.resent_chunks, expert_steps=core.expert_steps,
                           handovers=core.handovers, watched=core.watched,
                           expert_timeouts=expert_timeouts, weight_versions=core.weight_versions,
                           aborted=self.aborted, done=done)


def step_ready(lanes: list[Lane], rng: np.random.Generator, may_step: Callable[[Lane], bool]) -> list[Lane]:
    """Step once every lane with steps left for which ``may_step`` (its credit) holds, deciding from one
    batched MC pass (masks from ``rng``) of the policy the lanes share; returns the lanes that stepped."""
    ready = [lane for lane in lanes if lane.active and may_step(lane)]
    if ready:
        cfg, policy = ready[0].core.cfg, ready[0].core.policy
        assert policy is not None, "the lanes have weights"
        q_det, q_mc = policy.mc_q_values_batch(np.stack([lane.obs for lane in ready]),
                                                             cfg.uncertainty.passes, rng)
        actions, b = agent_proposals(q_det, q_mc, cfg.uncertainty)
        for lane, action, lane_b in zip(ready, actions.tolist(), b.tolist()):
            lane.step(action, lane_b)
    return ready
