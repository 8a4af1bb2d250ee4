"""The evaluation actor: the greedy agent alone (no expert, no exploration, nothing stored).

Every ``eval.every_steps`` env steps of training it takes the newest weights, plays a short screen
of ``screen_episodes``; only a screen at or above the solve threshold earns the full
``eval.episodes`` run that can declare the task solved (an independent sample, so the screen's
selection does not bias it). On the final weights it always plays the full evaluation. With
``eval.deliver = "best"`` that one is a candidate like the others, and the final evaluation plays the
best of them (:mod:`actors.eval_journal`) again on fresh episodes; with ``"final"`` the final weights'
own is the final evaluation. Then it exits.
Each result is resent until the learner acknowledges it (:mod:`actors.eval_delivery`), and the next
evaluation waits for that. Its ``step`` plays one whole evaluation when one is due.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import gymnasium as gym
import numpy as np

from actors.eval_delivery import ResultSender
from actors.eval_journal import EvaluatorJournal
from actors.node import ActorNode
from actors.outcomes import outcome_rule
from actors.policy import NumpyQNetwork
from protocol.bus import Bus, run_steps
from protocol.config import Config
from protocol.envs import OUTCOMES, facts, make_env, solve_threshold
from protocol.keys import Keys
from protocol.messages import EvalResult, PolicyWeights

log = logging.getLogger(__name__)

WAIT_S = 0.1
RETRY_S = 0.5


class Episode(NamedTuple):
    """One episode: its return, outcome and length in steps."""

    ret: float
    outcome: str
    length: int


def play_episode(env: gym.Env, act: Callable[[np.ndarray], int], seed: int, outcome: Callable[[bool, bool, float], str],
                 on_step: Callable[[int], None] = lambda t: None) -> Episode:
    """One episode of the policy ``act`` (observation → action) from ``env.reset(seed=seed)``; ``on_step(t)`` is
    called at the reset (t = 0) and after each step t (an env made with ``render_mode="rgb_array"`` may
    render its frame there)."""
    obs, _ = env.reset(seed=seed)
    on_step(0)
    done, total, t = False, 0.0, 0
    while not done:
        obs, reward, terminated, truncated, _ = env.step(act(obs))
        total += float(reward)
        t += 1
        on_step(t)
        done = terminated or truncated
    return Episode(total, outcome(terminated, truncated, float(reward)), t)


def greedy_episode(env: gym.Env, policy: NumpyQNetwork, seed: int, outcome: Callable[[bool, bool, float], str],
                   on_step: Callable[[int], None] = lambda t: None) -> Episode:
    """:func:`play_episode` of the greedy agent: argmax of Q with dropout off."""
    return play_episode(env, lambda obs: int(np.argmax(policy.q_values(obs))), seed, outcome, on_step)


def play_greedy(env: gym.Env, policy: NumpyQNetwork, episodes: int, seed: int, outcome: Callable[[bool, bool, float], str],
                abort: Callable[[], bool] = lambda: False) -> tuple[np.ndarray, dict[str, float]]:
    """Returns and outcome counts of ``episodes`` greedy episodes, episode i from the reset seed ``seed + i``.

    If ``abort()`` turns true between episodes, only the episodes played so far are returned."""
    returns = np.zeros(episodes, np.float32)
    counts = dict.fromkeys(OUTCOMES, 0.0)
    for i in range(episodes):
        if abort():
            return returns[:i], counts
        episode = greedy_episode(env, policy, seed + i, outcome)
        returns[i] = episode.ret
        counts[episode.outcome] += 1
    return returns, counts


class EvaluationActor:
    def __init__(self, cfg: Config, bus: Bus, keys: Keys, stop: threading.Event, journal: Path | None = None) -> None:
        """With ``journal`` (a directory) the result awaiting its acknowledgement is kept in
        ``evaluator.pending`` there, and a restarted evaluator delivers it first; what it must remember to
        deliver the best policy is kept in ``evaluator.state`` (:class:`EvaluatorJournal`)."""
        self.cfg, self.bus, self.keys, self.stop = cfg, bus, keys, stop
        self.clock = bus.clock
        self.node = ActorNode(bus, keys, "evaluator")
        self.sender = ResultSender(bus, keys, cfg.transport.resend_after_s,
                                   journal / "evaluator.pending" if journal is not None else None)
        self.env = make_env(cfg.run.env_id)
        self.seed = cfg.actor_seed(-1)
        self.journal = EvaluatorJournal(journal / "evaluator.state" if journal is not None else None,
                                        cfg.eval.every_steps)
        self.deliver_best = cfg.eval.deliver == "best"
        self.outcome = outcome_rule(cfg.run.env_id)
        self.threshold = solve_threshold(cfg.run.env_id, cfg.run.solve_threshold)
        self.started = self.clock.now()
        self.final_sent = False
        self.fetched = False

    def _evaluate(self, weights: PolicyWeights, episodes: int, final: bool, next_at: int | None = None) -> EvalResult | None:
        """Play one evaluation and send it (``final``: as the run's final evaluation); None if shut down
        before it was complete. A full one that is not final is a candidate for the best weights, which it
        joins once the learner acknowledges it. ``next_at``: the env steps of the evaluation due after this
        one, journaled with it, and with it the full evaluation a screen that reached the threshold earned."""
        policy = NumpyQNetwork.from_weights(weights)
        if (policy.obs_dim, policy.n_actions) != facts(self.env)[:2]:
            raise ValueError(f"weights for {policy.obs_dim}→{policy.n_actions} do not fit {self.cfg.run.env_id}")
        log.info("eval v%d @%d env steps: playing %d episodes", weights.version, weights.env_steps, episodes)
        returns, counts = play_greedy(self.env, policy, episodes, self.seed + 10_000 * self.journal.begin(),
                                      self.outcome, self._halted)
        if len(returns) < episodes:
            return None
        result = EvalResult(weight_version=weights.version, env_steps=weights.env_steps, returns=returns,
                            outcomes=counts, final=final)
        log.info("eval v%d @%d env steps: %d episodes, mean %.1f ± %.1f%s", weights.version, weights.env_steps,
                 episodes, returns.mean(), returns.std(), " (final)" if final else "")
        mean = float(returns.mean())
        candidate = (mean, weights) if self.cfg.eval.is_candidate(episodes, final) else None
        passed = episodes < self.cfg.eval.episodes and self.threshold is not None and mean >= self.threshold
        self.journal.played_one(result.identity, candidate,
                                None if next_at is None else (next_at, weights if passed else None))
        self.sender.send(result)
        return result

    def _fresh(self, weights: PolicyWeights, episodes: int) -> bool:
        """Whether this evaluation (not final) is still to play: a successor does not play one an earlier
        incarnation played, whose result the learner may have logged already."""
        return (weights.version, episodes, False) not in self.journal.played

    def _halted(self) -> bool:
        return self.stop.is_set() or self.node.inbound.shutdown.is_set()

    def step(self) -> float | None:
        """Deliver the result in flight first; then the evaluation that is due: the full one after a screen
        that reached the threshold, one every ``eval.every_steps`` of training, the full one on the final
        weights, and with ``eval.deliver = "best"`` then the best weights' again (after the final
        evaluation's acknowledgement the evaluator is done)."""
        if self._halted():
            return None
        if not self.fetched:
            return self._fetch()
        if not self.sender.delivered():
            return min(self.sender.next_due() or WAIT_S, WAIT_S)
        if self.journal.unconfirmed is not None:
            identity = self.journal.unconfirmed[0]
            if identity in self.sender.acked or identity in self.sender.duplicates:
                self.journal.acknowledged(identity, kept=identity in self.sender.kept)
        if self.final_sent:
            return None
        e = self.cfg.eval
        if self.journal.full_due is not None:
            weights = self.journal.full_due
            if self._fresh(weights, e.episodes):
                self._evaluate(weights, e.episodes, final=False, next_at=self.journal.next_at)
            else:
                self.journal.due(self.journal.next_at, None)
            return 0.0
        latest = self.node.inbound.take_weights(-1)
        assert latest is not None, "fetched before the first step"
        if latest.final:
            if self.deliver_best and self._fresh(latest, e.episodes):
                self._evaluate(latest, e.episodes, final=False)
                return 0.0
            delivered = self.journal.best_weights if self.deliver_best else latest
            if delivered is None:
                log.warning("no full evaluation joined the best weights; the final evaluation plays the final ones")
                delivered = latest
            self.final_sent = self._evaluate(delivered, e.episodes, final=True) is not None
            return 0.0
        if latest.env_steps < self.journal.next_at:
            return WAIT_S
        next_at = (latest.env_steps // e.every_steps + 1) * e.every_steps
        episodes = e.screen_episodes if 0 < e.screen_episodes < e.episodes else e.episodes
        if not self._fresh(latest, episodes):
            self.journal.due(next_at, None)
            return 0.0
        self._evaluate(latest, episodes, final=False, next_at=next_at)
        return 0.0

    def _fetch(self) -> float:
        """The learner's first weights, then whatever an earlier incarnation left to deliver."""
        if self.node.fetch_latest_weights() is None:
            if self.clock.now() - self.started > self.cfg.transport.startup_timeout_s:
                raise RuntimeError("no weights from the learner")
            return RETRY_S
        self.fetched = True
        self.journal.not_in_flight(self.sender.identity if self.sender.send_pending() else None)
        return 0.0

    def run(self) -> None:
        run_steps(self, self.bus)

    def close(self) -> None:
        self.sender.close()
        self.node.close()
        self.env.close()
