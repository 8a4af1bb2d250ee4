"""The run's books as the learner keeps them: every episode summary and every evaluation logged once,
durably, and what they say (:class:`Progress`), the weights that solved the task and, with
``eval.deliver = "best"``, the weights the run delivers.

Transport-free: the learner's shell hands in the messages and acknowledges them after :meth:`RunLog.sync`
(episodes) or the return of :meth:`RunLog.evaluation` (evaluations, synced before it returns). A learner
restarted on the same run directory reads both files back, so it counts what was logged before and
drops the resends of those.
"""

from __future__ import annotations

import logging
import os
import shutil
import types
from collections import OrderedDict
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from learner.accounting import EpisodeLedgers
from learner.board import RunBoard
from learner.durable import write_checkpoint
from learner.progress import Progress, eval_record
from protocol.bus import Clock
from protocol.config import Config
from protocol.envs import solve_threshold
from protocol.messages import EpisodeSummary, EvalAck, EvalResult
from protocol.records import JsonLines

log = logging.getLogger(__name__)

RECENT_VERSIONS = 256
"""Weight versions held, so the ones an evaluation judged (solving, or a candidate for the delivered policy)
can still be saved when its result comes."""


class RunLog:
    """``episodes.jsonl``, ``evals.jsonl``, the progress they make, ``checkpoints/solved.ckpt`` and
    ``checkpoints/best.ckpt``; each new episode and evaluation also goes to ``board`` (TensorBoard), if given."""

    def __init__(self, cfg: Config, run_dir: Path, actors: Iterable[int], clock: Clock,
                 board: RunBoard | None = None) -> None:
        """``clock`` gives the ``wall_time`` of each logged episode."""
        self.cfg, self.clock, self.board = cfg, clock, board
        threshold = solve_threshold(cfg.run.env_id, cfg.run.solve_threshold)
        if threshold is None:
            log.warning("%s defines no reward_threshold and run.solve_threshold is unset: never judged solved",
                        cfg.run.env_id)
        self.progress = Progress(threshold, cfg.eval.episodes, cfg.run.max_episodes,
                                 replayed_final=cfg.eval.deliver == "best")
        self.episodes = JsonLines(run_dir / "episodes.jsonl", cfg.learner.log_sync)
        self.ledgers = EpisodeLedgers(actors, self.episodes.records)
        self.evals = JsonLines(run_dir / "evals.jsonl", cfg.learner.log_sync)
        self.evals_logged = {(r["weight_version"], r["episodes"], r["final"]) for r in self.evals.records}
        self.eval_resends_dropped = 0
        self.recent_params: OrderedDict[int, list[np.ndarray]] = OrderedDict()
        self.solved_path = run_dir / "checkpoints" / "solved.ckpt"
        self.best_path = run_dir / "checkpoints" / "best.ckpt"
        self.candidates = run_dir / "checkpoints" / "candidates"
        self.deliver_best = cfg.eval.deliver == "best"
        for record in self.episodes.records:
            self.progress.on_episode(types.SimpleNamespace(**record))
        for record in self.evals.records:
            self.progress.on_eval(record)
        self.solved_checkpoint = self.solved_path if self.progress.solved_at is not None and self.solved_path.exists() \
            else None
        self.best_checkpoint: Path | None = None
        if self.deliver_best and self.progress.final_eval is not None:
            self._promote(self.progress.final_eval["weight_version"])

    def episode(self, msg: EpisodeSummary, env_steps: int, expert_trust: float | None = None) -> bool:
        """Log a new summary (``env_steps``, ``expert_trust``: the learner's count and its trust in the
        expert, ``learner.trust.ExpertTrust``, when it came) and count it; a resent one already logged is
        dropped. True once the episode budget is used up. ValueError for an actor not in the run."""
        if not self.ledgers.accept(msg.actor_id, msg.seq):
            return False
        fields = {k: getattr(msg, k) for k in msg.SCHEMA}
        self.episodes.write({**fields, "gaps": msg.gaps.tolist(), "person_gaps": msg.person_gaps.tolist(),
                             "learner_env_steps": env_steps, "expert_trust": expert_trust, "wall_time": self.clock.wall()})
        if self.board is not None:
            self.board.episode(msg, env_steps)
        return self.progress.on_episode(msg)

    def evaluation(self, msg: EvalResult) -> tuple[bool, bool]:
        """Log a new evaluation, synced before this returns, and judge it: (logged, solved by it). A
        resent one already logged is dropped: (False, False)."""
        if msg.identity in self.evals_logged:
            self.eval_resends_dropped += 1
            return False, False
        record = eval_record(msg)
        if self._is_candidate(msg):
            self._save(self._candidate(msg.weight_version), msg.weight_version, record)
        self.evals.write(record)
        self.evals.sync()
        self.evals_logged.add(msg.identity)
        solved = self.progress.on_eval(record)
        if self.board is not None:
            self.board.evaluation(record, solved)
        if solved:
            log.info("solved at %d env steps (mean %.1f over %d episodes)", self.progress.solved_at,
                     record["mean_return"], record["episodes"])
            if self._save(self.solved_path, msg.weight_version, record):
                self.solved_checkpoint = self.solved_path
        if self.deliver_best and msg.final:
            self._promote(msg.weight_version)
        return True, solved

    def ack(self, msg: EvalResult, logged: bool) -> EvalAck:
        """The acknowledgement of ``msg`` once :meth:`evaluation` returned ``logged``: whether it was new,
        and whether its weights are kept as a candidate for the delivered policy."""
        kept = self._is_candidate(msg) and self._candidate(msg.weight_version).exists()
        return EvalAck(*msg.identity, duplicate=not logged, kept=kept)

    def _is_candidate(self, msg: EvalResult) -> bool:
        return self.cfg.eval.is_candidate(int(msg.returns.shape[0]), msg.final)

    def _candidate(self, version: int) -> Path:
        return self.candidates / f"v{version}.ckpt"

    def _promote(self, version: int) -> None:
        """The final evaluation played ``version`` again: its candidate becomes ``best.ckpt``, the others go.

        Each full evaluation's weights are kept as ``checkpoints/candidates/v<version>.ckpt`` (written before
        its record, so a logged candidate has its file) until the final evaluation names the ones the
        evaluator chose. Also run by a learner restarted after the final evaluation was logged."""
        candidate = self._candidate(version)
        if candidate.exists():
            os.replace(candidate, self.best_path)
        if self.best_path.exists():
            self.best_checkpoint = self.best_path
        else:
            log.warning("the final evaluation played v%d, whose weights no full evaluation kept: no best.ckpt", version)
        self.discard_candidates()

    def discard_candidates(self) -> None:
        """Remove the candidates' weights (the final evaluation made its choice, or the run ends without one)."""
        shutil.rmtree(self.candidates, ignore_errors=True)

    def remember(self, version: int, params: list[np.ndarray]) -> None:
        """The parameters of a weight version just published."""
        self.recent_params[version] = params
        while len(self.recent_params) > RECENT_VERSIONS:
            self.recent_params.popitem(last=False)

    def _save(self, path: Path, version: int, record: dict) -> bool:
        """Keep the weights an evaluation judged (solving, or a candidate for the delivered policy): training
        goes on and DQN's greedy policy swings. False if they are no longer held."""
        params = self.recent_params.get(version)
        if params is None:
            log.warning("weights v%d of the evaluation %s are no longer held; not saved", version, path.name)
            return False
        path.parent.mkdir(parents=True, exist_ok=True)
        write_checkpoint(path, {"params": params, "dropout": self.cfg.network.dropout,
                                "layer_norm": self.cfg.network.layer_norm, "eval": record})
        return True

    def sync(self) -> None:
        """Make the logged episode summaries durable (before :meth:`acked` may be sent)."""
        self.episodes.sync()

    def acked(self) -> dict[int, int]:
        """Each actor's contiguous count of logged summaries: its ``Credits.acked_episodes``."""
        return self.ledgers.acked()

    def stats(self, last_version: int) -> dict:
        """The summary's figures of episodes, evaluations and the solve; ``last_version``: the run's last
        weights, whose own evaluation is ``last_eval``."""
        progress = self.progress
        return {
            "episodes": progress.episodes, "outcomes": progress.outcomes,
            "episode_resends_dropped": self.ledgers.duplicates,
            "eval_results": {"logged": len(self.evals_logged), "resends_dropped": self.eval_resends_dropped},
            "evals": progress.evals, "final_eval": progress.final_eval, "solved_at_env_steps": progress.solved_at,
            "solve_threshold": progress.threshold,
            "solved_checkpoint": str(self.solved_checkpoint) if self.solved_checkpoint else None,
            "best_eval": progress.best_eval, "last_eval": progress.last_weights_eval(last_version),
            "best_checkpoint": str(self.best_checkpoint) if self.best_checkpoint else None,
        }

    def close(self) -> None:
        self.episodes.close()
        self.evals.close()
