"""The actor without transport: for each observation an action with its uncertainty and its source,
and from each env step the transitions and, at an episode's end, its summary.

One step: M+1 batched forward passes of the broadcast weights (one batch for all the envs of a process:
actors/lanes.py) → b (eq. 1) → the expert is asked when
the method says so (b ≥ λ, eq. 3; every step for a watching expert, or while a person holds
control: actors/guidance.py) → ε-exploration on the agent's
steps → the caller runs ``env.step`` → :meth:`ActorCore.observe` completes the n-step return of step
t − n + 1 (eq. 4's tuple) and counts the episode.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from actors.control import ControlTransfer
from actors.guidance import Ask, Guidance
from actors.handovers import Handovers
from actors.nstep import NStepReturns
from actors.outcomes import outcome_rule
from actors.policy import NumpyQNetwork
from actors.uncertainty import decision_uncertainties
from protocol.config import Config, UncertaintySection
from protocol.messages import (
    SOURCES,
    EpisodeSummary,
    InterventionRequest,
    PolicyWeights,
    Transition,
    wire_lambda,
)

PERSON = "human"
"""The source of a step a person chose at the operator page; its steps and handovers are counted apart
(what the page shows the person they have paid)."""


class Decision(NamedTuple):
    """What the actor does in one step: ``action``, taken by ``source`` (one of SOURCES), with the
    agent's uncertainty ``b`` and the action the agent proposed either way; ``watched``: an expert was
    shown the step (asked about it), whoever then acted."""

    action: int
    b: float
    source: str
    agent_action: int
    watched: bool

    @property
    def by_expert(self) -> bool:
        return self.source != "agent"


def agent_proposals(q_det: np.ndarray, q_mc: np.ndarray, u: UncertaintySection) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 2's action (argmax of the row without dropout) and eq. 1's b for N decisions at once, from
    the batched pass: ``q_det`` (N, A) and the MC samples ``q_mc`` (N, M, A)."""
    actions = np.argmax(q_det, axis=1)
    return actions, decision_uncertainties(q_mc, actions, u.scalar, u.tau_inv)


class ActorCore:
    """One training actor's algorithm: eqs. 1-4, exploration, episode accounting; no env, no bus.

    ``ask`` sends an intervention request to the expert and returns its reply, or None when none came
    in time (the agent then acts); it is None for a method without an expert. The expert's steps go
    through :class:`~actors.guidance.Guidance` (a person may hold control, make the actor wait for them,
    and pace it), which sleeps with ``sleep`` on ``clock``.
    """

    def __init__(self, cfg: Config, actor_id: int, obs_dim: int, n_actions: int, ask: Ask | None,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep) -> None:
        self.cfg, self.actor_id, self.obs_dim, self.n_actions = cfg, actor_id, obs_dim, n_actions
        self.query = cfg.method.query
        self.guidance = Guidance(ask, clock, sleep, actor_id) if ask is not None and self.query != "none" else None
        self.rng = self._seeded(0)
        n, c = cfg.logical_actors, cfg.control
        self.demo_steps = cfg.demonstration[0] // n
        self.control = ControlTransfer(c.mode, c.threshold, c.rate_start, c.rate_end, c.rate_decay_steps,
                                       c.window, cfg.expert_budget_share(actor_id), c.agree_window)
        self.returns = NStepReturns(cfg.learner.n_step, cfg.learner.gamma)
        self.outcome = outcome_rule(cfg.run.env_id)
        self.policy: NumpyQNetwork | None = None
        self.version = -1
        self.weight_versions, self._stepped_version = 0, -1
        self.steps = self.episodes = self.finished = self.expert_steps = self.handovers = self.watched = 0
        self.person_steps = self.person_handovers = 0
        self._start_episode()

    def _start_episode(self) -> None:
        self.ep_return, self.ep_len, self.ep_expert, self.ep_watched = 0.0, 0, 0, 0
        self.ep_handovers, self.ep_person_handovers = Handovers(), Handovers()
        self.expert_holds = False

    def _seeded(self, steps: int) -> np.random.Generator:
        """The actor's generator from its seed and the env steps it has taken: a restarted incarnation
        explores on, it does not replay the dead one's draws."""
        return np.random.default_rng((self.cfg.actor_seed(self.actor_id), steps))

    def set_weights(self, weights: PolicyWeights) -> None:
        self.set_policy(NumpyQNetwork.from_weights(weights), weights.version)

    def set_policy(self, policy: NumpyQNetwork, version: int) -> None:
        """Act with ``policy`` (weights of ``version``), which the envs of one process share."""
        if (policy.obs_dim, policy.n_actions) != (self.obs_dim, self.n_actions):
            raise ValueError(f"weights for {policy.obs_dim}→{policy.n_actions}, "
                             f"env {self.cfg.run.env_id} is {self.obs_dim}→{self.n_actions}")
        self.policy, self.version = policy, version

    @property
    def global_step(self) -> int:
        """The run's env step as this actor estimates it (schedules are over the whole run)."""
        return self.steps * self.cfg.logical_actors

    def select(self, obs: np.ndarray) -> Decision:
        """The step's decision with this actor's own MC pass (masks from its generator)."""
        assert self.policy is not None, "no weights yet"
        q_det, q_mc = self.policy.mc_q_values_batch(np.asarray(obs)[None], self.cfg.uncertainty.passes, self.rng)
        actions, b = agent_proposals(q_det, q_mc, self.cfg.uncertainty)
        return self.decide(obs, int(actions[0]), float(b[0]))

    def decide(self, obs: np.ndarray, agent_action: int, b: float) -> Decision:
        """The step's decision given the agent's proposal and its b (:func:`agent_proposals`): eq. 3,
        then ε on the agent's steps."""
        t, asking = self.global_step, False
        if self.guidance is not None:
            asks = self.control.budget_left if self.query == "watch" else self.control.expert_acts(b, t)
            asks = asks or ((self.expert_holds or self.steps < self.demo_steps) and self.control.budget_left)
            asking = asks or self.guidance.holding
            reply = self.guidance.decide(self._request(obs, agent_action, b), asks) if asking else None
            self.control.record_step(reply is not None)
            self.expert_holds = reply is not None and self.cfg.control.until_agree and reply.action != agent_action
            if reply is not None:
                self.control.record_agreement(reply.action == agent_action)
                return Decision(reply.action, b, reply.source, agent_action, True)
        if self.rng.random() < self.cfg.exploration.epsilon(t):
            return Decision(int(self.rng.integers(self.n_actions)), b, "agent", agent_action, asking)
        return Decision(agent_action, b, "agent", agent_action, asking)

    @property
    def lam(self) -> float:
        """The λ of the last decision (eq. 3)."""
        return self.control.last_lambda

    def _request(self, obs: np.ndarray, agent_action: int, b: float) -> InterventionRequest:
        return InterventionRequest(actor_id=self.actor_id, episode=self.episodes, step=self.ep_len,
                                   obs=np.asarray(obs, np.float32), agent_action=agent_action, b=float(b),
                                   lam=wire_lambda(self.lam), held=False, n_actions=self.n_actions,
                                   kind="watch" if self.query == "watch" else "takeover")

    def observe(self, obs: np.ndarray, decision: Decision, reward: float, next_obs: np.ndarray, terminated: bool,
                truncated: bool) -> tuple[list[Transition], EpisodeSummary | None]:
        """The transitions this step completes, and the episode's summary if it ended."""
        tags = {"b": decision.b, "source": SOURCES.index(decision.source), "agent_action": decision.agent_action,
                "policy_version": self.version, "episode": self.episodes}
        rows = self.returns.step(obs, decision.action, reward, next_obs, terminated, truncated, tags)
        if self.version != self._stepped_version:
            self.weight_versions, self._stepped_version = self.weight_versions + 1, self.version
        self.steps += 1
        self.ep_return += reward
        self.ep_len += 1
        self.ep_expert += decision.by_expert
        self.expert_steps += decision.by_expert
        self.handovers += self.ep_handovers.step(decision.by_expert)
        self.ep_watched += decision.watched
        self.watched += decision.watched
        by_person = decision.source == PERSON
        self.person_steps += by_person
        self.person_handovers += self.ep_person_handovers.step(by_person)
        if not (terminated or truncated):
            return rows, None
        summary = EpisodeSummary(actor_id=self.actor_id, seq=self.finished, episode=self.episodes, ret=self.ep_return,
                                 length=self.ep_len, expert_steps=self.ep_expert, handovers=self.ep_handovers.count,
                                 watched=self.ep_watched, gaps=self.ep_handovers.gap_array(),
                                 person_gaps=self.ep_person_handovers.gap_array(),
                                 outcome=self.outcome(terminated, truncated, reward),
                                 env_steps=self.steps, policy_version=self.version)
        self.episodes += 1
        self.finished += 1
        self._start_episode()
        return rows, summary

    def resume(self, steps: int, episodes: int, finished: int, expert_steps: int, handovers: int, watched: int,
               expert_budget_used: int, person_steps: int, person_handovers: int) -> None:
        """Continue the counters of an earlier incarnation of this actor (schedules, budget, numbering,
        the steps an expert watched, a person's steps and handovers); ``finished``: its episodes that ended
        (the others were aborted), which numbers its summaries."""
        self.steps, self.episodes, self.finished, self.expert_steps = steps, episodes, finished, expert_steps
        self.handovers, self.watched = handovers, watched
        self.person_steps, self.person_handovers = person_steps, person_handovers
        self.control.used = expert_budget_used
        self.rng = self._seeded(steps)

    def flush(self, obs: np.ndarray) -> list[Transition]:
        """The transitions still waiting in the n-step window (the actor stops mid-episode)."""
        return self.returns.flush(obs)
