"""The evaluation actor: the greedy agent alone (no expert, no exploration, nothing stored).

Every ``eval.every_steps`` env steps of training it takes the newest weights, plays a short screen
of ``screen_episodes``; only a screen at or above the solve threshold earns the full
``eval.episodes`` run that can declare the task solved (an independent sample, so the screen's
selection does not bias it). On the final weights it always plays the full evaluation, then exits.
Each result is delivered until the learner acknowledges it (:mod:`actors.eval_delivery`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from actors.eval_delivery import ResultSender
from actors.node import ActorNode
from actors.outcomes import outcome_rule
from actors.policy import NumpyQNetwork
from protocol.config import Config
from protocol.envs import OUTCOMES, facts, make_env, solve_threshold
from protocol.keys import Keys
from protocol.messages import EvalResult, PolicyWeights

log = logging.getLogger(__name__)


def play_greedy(env, policy: NumpyQNetwork, episodes: int, seed: int, outcome: Callable[[bool, bool, float], str],
                abort: Callable[[], bool] = lambda: False) -> tuple[np.ndarray, dict[str, float]]:
    """Returns and outcome counts of ``episodes`` greedy episodes, the first reset seeded by ``seed``.

    If ``abort()`` turns true between episodes, only the episodes played so far are returned."""
    returns = np.zeros(episodes, np.float32)
    counts = dict.fromkeys(OUTCOMES, 0.0)
    for i in range(episodes):
        if abort():
            return returns[:i], counts
        obs, _ = env.reset(seed=seed + i)
        done, total = False, 0.0
        while not done:
            obs, reward, terminated, truncated, _ = env.step(int(np.argmax(policy.q_values(obs))))
            total += float(reward)
            done = terminated or truncated
        returns[i] = total
        counts[outcome(terminated, truncated, float(reward))] += 1
    return returns, counts


class EvaluationActor:
    def __init__(self, cfg: Config, session: zenoh.Session, keys: Keys, stop: threading.Event,
                 journal: Path | None = None) -> None:
        """With ``journal`` (a directory) the result awaiting its acknowledgement is kept in
        ``evaluator.pending`` there, and a restarted evaluator delivers it first."""
        self.cfg, self.session, self.keys, self.stop = cfg, session, keys, stop
        self.node = ActorNode(session, keys, "evaluator")
        self.sender = ResultSender(session, keys, cfg.transport.resend_after_s,
                                   journal / "evaluator.pending" if journal is not None else None, stop, self._halted)
        self.env = make_env(cfg.run.env_id)
        self.seed = cfg.actor_seed(-1)
        self.evals = 0
        self.outcome = outcome_rule(cfg.run.env_id)
        self.threshold = solve_threshold(cfg.run.env_id, cfg.run.solve_threshold)

    def _evaluate(self, weights: PolicyWeights, episodes: int) -> EvalResult | None:
        """Play one evaluation and deliver it; None if shut down before it was complete."""
        policy = NumpyQNetwork(weights.params, weights.dropout)
        if (policy.obs_dim, policy.n_actions) != facts(self.env)[:2]:
            raise ValueError(f"weights for {policy.obs_dim}→{policy.n_actions} do not fit {self.cfg.run.env_id}")
        log.info("eval v%d @%d env steps: playing %d episodes", weights.version, weights.env_steps, episodes)
        returns, counts = play_greedy(self.env, policy, episodes, self.seed + 10_000 * self.evals, self.outcome,
                                      self._halted)
        self.evals += 1
        if len(returns) < episodes:
            return None
        result = EvalResult(weight_version=weights.version, env_steps=weights.env_steps, returns=returns,
                            outcomes=counts, final=weights.final)
        log.info("eval v%d @%d env steps: %d episodes, mean %.1f ± %.1f%s", weights.version, weights.env_steps,
                 episodes, returns.mean(), returns.std(), " (final)" if weights.final else "")
        self.sender.send(result)
        return result

    def _halted(self) -> bool:
        return self.stop.is_set() or self.node.inbound.shutdown.is_set()

    def run(self) -> None:
        if self.node.fetch_latest_weights(self.cfg.transport.startup_timeout_s, self.stop,
                                          self.node.inbound.shutdown) is None:
            raise RuntimeError("no weights from the learner")
        self.sender.send_pending()
        e = self.cfg.eval
        next_at = e.every_steps
        while not self._halted():
            weights = self.node.inbound.take_weights(-1)
            if weights.final:
                self._evaluate(weights, e.episodes)
                return
            if weights.env_steps < next_at:
                self.stop.wait(0.1)
                continue
            next_at = (weights.env_steps // e.every_steps + 1) * e.every_steps
            if e.screen_episodes and e.screen_episodes < e.episodes:
                screen = self._evaluate(weights, e.screen_episodes)
                if screen is None or self.threshold is None or float(screen.returns.mean()) < self.threshold:
                    continue
            self._evaluate(weights, e.episodes)

    def close(self) -> None:
        self.node.close()
        self.env.close()
