"""The learner's shell: the bus on one side; LearnerCore, RunLog, the durable store and the Roster on the other.

One :meth:`Learner.step`: hand every received message to its handler (a new chunk to the core and the
durable log, an episode summary or an evaluation to the RunLog, an evaluation acknowledged once synced),
run up to ``UPDATES_PER_PASS`` updates, publish weights when the core has a new version, checkpoint every
``learner.checkpoint_every`` updates; every ``CREDIT_INTERVAL_S`` sync the log and ``episodes.jsonl`` and
grant credits (which acknowledge only what is durable); publish metrics on their cadence. Once the
:class:`~learner.roster.Roster` says every actor is done, the final weights go out, resent until the final
evaluation is logged (:class:`~learner.roster.Ending`), then ``shutdown``, the stats and a checkpoint. On
``stop`` (SIGINT/SIGTERM) the learner checkpoints and ends without finishing, so ``udwer run --resume``
continues; a learner started on a run directory with a checkpoint or a log rebuilds the acknowledged state
from them first (:mod:`learner.durable`).
"""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path

import torch

from learner.board import RunBoard
from learner.core import LearnerCore
from learner.durable import DurableStore, learner_state, recover, write_checkpoint
from learner.guidance_data import GuidanceWriter, read_guidance
from learner.inbox import Arrival, LearnerInbox, Presence, Window
from learner.roster import Ending, Roster, run_stats
from learner.run_log import RunLog
from learner.threads import learner_threads
from protocol.bus import Bus, Inbox, run_steps
from protocol.codec import encode
from protocol.config import Config
from protocol.envs import env_facts
from protocol.keys import Keys
from protocol.messages import ActorStatus, Control, EpisodeSummary, EvalAck, EvalResult, Metrics, TransitionChunk
from protocol.records import JsonLines
from protocol.resend import Resender

log = logging.getLogger(__name__)

CREDIT_INTERVAL_S = 0.01
UPDATES_PER_PASS = 16
IDLE_S = 0.005
FINAL_RESEND_S = 2.5


class Learner:
    def __init__(self, cfg: Config, bus: Bus, keys: Keys, run_dir: Path, stop: threading.Event) -> None:
        self.cfg, self.bus, self.keys, self.run_dir, self.stop = cfg, bus, keys, run_dir, stop
        self.clock = bus.clock
        threads, why = learner_threads(cfg.learner.threads, cfg.logical_actors)
        torch.set_num_threads(threads)
        log.info("learner uses %d intra-op thread(s) (%s)", threads, why)
        env = env_facts(cfg.run.env_id)
        self.core = LearnerCore(cfg, env.obs_dim, env.n_actions)
        for chunk in read_guidance(cfg.run.guidance):
            self.core.preload(chunk)
        if cfg.run.guidance:
            log.info("preloaded %d expert rows from %s", self.core.preloaded_expert_rows, ", ".join(cfg.run.guidance))
        run_dir.mkdir(parents=True, exist_ok=True)
        self.durable = DurableStore(run_dir / "checkpoints", cfg.learner.log_sync)
        recovered, self.redone_updates, self.recovery_problems = recover(self.core, self.durable)
        self.board = RunBoard(run_dir / "tb")
        self.books = RunLog(cfg, run_dir, self.core.ledgers, self.clock, self.board)
        self.roster = Roster(self.core.ledgers, cfg.transport.departure_grace_s)
        if recovered:
            self.roster.all_departed(self.clock.now())
        self.metrics_log = JsonLines(run_dir / "metrics.jsonl")
        self.guidance = GuidanceWriter(run_dir / "guidance.msgpack") if cfg.method.uses_expert else None
        self.inbox = LearnerInbox(cfg.transport.inbox_size)
        self.inboxes = [Inbox(TransitionChunk, self.inbox.offer, lambda m: keys.transitions(m.actor_id), raw=True),
                        Inbox(EpisodeSummary, self.inbox.put, lambda m: keys.episodes(m.actor_id)),
                        Inbox(ActorStatus, self.inbox.put, lambda m: keys.actor_status(m.actor_id)),
                        Inbox(EvalResult, self.inbox.put), Inbox(Metrics, self.board.role_metrics)]
        keyed = (keys.transitions("*"), keys.episodes("*"), keys.actor_status("*"), keys.eval_results, keys.metrics_all)
        self.handles = [bus.subscribe(key, inbox.on) for key, inbox in zip(keyed, self.inboxes)]
        self.handles += [bus.watch(keys.alive_all("actor"), self.inbox.presence),
                         bus.watch(keys.alive("evaluator", "eval"), self.inbox.presence),
                         bus.serve(keys.weights_latest, lambda _key, _payload: self.weights_payload)]
        self.final = Resender(lambda payload: bus.put(keys.weights, payload), FINAL_RESEND_S, self.clock)
        self.evaluator_alive, self.stop_sent, self.finished = False, False, False
        self.ending: Ending | None = None
        self.publish_weights()
        self.handles.append(bus.announce(keys.alive("learner", 0)))
        self.next_credit = self.next_metrics = self.clock.now()
        self.window = Window(self.clock, self.core.ddqn.updates)

    def handle(self, msg) -> None:
        if isinstance(msg, Arrival):
            try:
                stored = self.core.ingest(msg.chunk)
            except ValueError as exc:
                log.warning("dropped: %s", exc)
                return
            if stored:
                self.durable.log_chunk(msg.payload)
                self.board.chunk(msg.chunk, self.core.replay.inserted)
                if self.guidance is not None:
                    self.guidance.add(msg.chunk)
        elif isinstance(msg, EpisodeSummary):
            try:
                if self.books.episode(msg, self.core.replay.inserted):
                    self.broadcast_stop("episode budget")
            except ValueError as exc:
                self.core.content_errors += 1
                log.warning("dropped: %s", exc)
        elif isinstance(msg, ActorStatus):
            self.roster.on_status(msg)
        elif isinstance(msg, EvalResult):
            logged, solved = self.books.evaluation(msg)
            if solved and self.cfg.run.stop_when_solved:
                self.broadcast_stop("solved")
            self.bus.put(self.keys.eval_acks, encode(EvalAck(*msg.identity, duplicate=not logged)))
            if self.books.progress.final_eval is not None:
                self.final.ack(1)
        elif isinstance(msg, Presence) and msg.actor_id is None:
            self.evaluator_alive = msg.alive
            if self.ending is not None:
                self.ending.on_evaluator(msg.alive, self.clock.now())
        elif isinstance(msg, Presence):
            self.roster.on_presence(msg.actor_id, msg.alive, self.clock.now())

    def publish_weights(self) -> None:
        msg = self.core.weights()
        self.durable.log_progress(msg.updates, msg.version)
        self.books.remember(msg.version, msg.params)
        self.weights_payload = encode(msg)
        if msg.final:
            self.final.put(0, self.weights_payload)
        else:
            self.bus.put(self.keys.weights, self.weights_payload)

    def grant_credits(self) -> None:
        """Sync the log and ``episodes.jsonl`` first: a chunk or a summary is acknowledged (and a chunk's
        expert rows join the guidance dataset) only once it is durable."""
        self.durable.sync()
        self.books.sync()
        if self.guidance is not None:
            self.guidance.write_durable()
        for credits in self.core.credits(self.roster.running(self.clock.now()), self.books.acked()):
            self.bus.put(self.keys.credits(credits.actor_id), encode(credits))

    def broadcast_stop(self, reason: str) -> None:
        if not self.stop_sent:
            self.bus.put(self.keys.control, encode(Control(command="stop", reason=reason)))
            self.stop_sent = True

    def checkpoint(self, background: bool = False) -> None:
        """A checkpoint of the whole core; ``background`` while training (the loop goes on meanwhile)."""
        self.durable.sync()
        self.durable.checkpoint(learner_state(self.core, self.redone_updates), background)

    def _train(self) -> bool:
        """One pass's updates; True if it ran all it may run per pass (more are probably due)."""
        before, version, every = self.core.ddqn.updates, self.core.version, self.cfg.learner.checkpoint_every
        started = self.clock.now()
        ran = self.core.train(UPDATES_PER_PASS)
        self.window.training += self.clock.now() - started
        if self.core.version != version:
            self.publish_weights()
        if self.core.ddqn.updates // every > before // every:
            self.checkpoint(background=True)
        return ran == UPDATES_PER_PASS

    def step(self) -> float | None:
        if self.stop.is_set() and self.ending is None:
            self.suspend()
            return None
        self.inbox.drain(self.handle)
        now = self.clock.now()
        if self.ending is not None:
            reason = "stopped" if self.stop.is_set() else self.ending.over(now, self.books.progress.final_eval is not None)
            if reason is not None:
                self.conclude(reason)
                return None
            self.final.resend_due()
            return min(self.ending.pause(now), self.final.next_due() or FINAL_RESEND_S)
        busy = self._train()
        if now >= self.next_credit:
            self.grant_credits()
            self.next_credit = now + CREDIT_INTERVAL_S
        if now >= self.next_metrics:
            self._publish_metrics(self.window.close(self.core.ddqn.updates))
            self.window = Window(self.clock, self.core.ddqn.updates)
            self.next_metrics = now + self.cfg.transport.metrics_every_s
        if self.roster.finished(now):
            self.core.conclude()
            self.broadcast_stop("finished")
            self.ending = Ending(self.cfg.transport, now, self.evaluator_alive)
            self.publish_weights()
            return 0.0
        return 0.0 if busy else IDLE_S

    def run(self) -> bool:
        """Train until every actor is done, then finish the run (True), or until ``stop`` and suspend (False)."""
        run_steps(self, self.bus)
        return self.finished

    def suspend(self) -> None:
        """Interrupted (SIGINT/SIGTERM): write the stats so far, then checkpoint; the run can be resumed.

        The stats go first: they are small, and the launcher kills a role still running 4 s after its
        SIGTERM; a checkpoint cut off there leaves the previous one and the log whole."""
        self._publish_metrics()
        (self.run_dir / "learner_stats.json").write_text(json.dumps(self.stats(), indent=2))
        self.checkpoint()

    def conclude(self, reason: str) -> None:
        """``shutdown`` to all, then the stats and checkpoints on disk."""
        if self.books.progress.final_eval is None:
            log.warning("finishing without a final evaluation: %s", reason)
        self.bus.put(self.keys.control, encode(Control(command="shutdown", reason="finished")))
        self._publish_metrics()
        write_checkpoint(self.run_dir / "checkpoints" / "final.ckpt", self.core.ddqn.state_dict())
        self.checkpoint()
        (self.run_dir / "learner_stats.json").write_text(json.dumps(self.stats(final=True), indent=2))
        self.finished = True

    def _publish_metrics(self, rates: dict[str, float] | None = None) -> None:
        core, progress = self.core, self.books.progress
        inserted = core.replay.inserted
        values = {"env_steps": inserted, "episodes": progress.episodes, "expert_steps": core.expert_steps,
                  "expert_share": core.expert_steps / max(inserted, 1), "recent_return": progress.recent_return,
                  "updates": core.ddqn.updates, **(rates or Window.IDLE), "weight_version": core.version,
                  "replay_expert_fraction": core.replay.expert_fraction,
                  "replay_fill": core.replay.size / core.replay.capacity, "protocol_errors": self.protocol_errors,
                  "policy_lag": core.policy_lag,
                  "last_eval": progress.evals[-1]["mean_return"] if progress.evals else 0.0, **core.last_stats}
        self.metrics_log.write({"wall_time": self.clock.wall(), **values})
        self.board.learner(values)
        self.bus.put(self.keys.metrics("learner", 0), encode(Metrics(role="learner", id="0", values=values)))

    @property
    def protocol_errors(self) -> int:
        return sum(i.errors for i in self.inboxes) + self.core.content_errors

    def stats(self, final: bool = False) -> dict:
        """The run's figures (:func:`learner.roster.run_stats`); ``final``: counted at the run's end."""
        guidance = {"path": str(self.guidance.path), "rows": self.guidance.rows} if self.guidance else None
        extra = {"guidance": guidance, "redone_updates": self.redone_updates, "protocol_errors": self.protocol_errors,
                 "recovery_problems": self.recovery_problems, "inbox_dropped_chunks": self.inbox.dropped_chunks}
        return run_stats(self.core, self.roster, self.books.stats(), self.durable, extra, final)

    def close(self) -> None:
        for handle in reversed(self.handles):
            handle.close()
        for log_file in (self.books, self.metrics_log, self.board, *([self.guidance] if self.guidance else [])):
            log_file.close()
        self.durable.close()
