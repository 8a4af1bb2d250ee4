"""The learner's shell: the bus on one side; LearnerCore, RunLog, the durable store and the Roster on the other.

One :meth:`Learner.step`: hand every received message to its handler (a new chunk to the core and the
durable log, an episode summary or an evaluation to the RunLog, an evaluation acknowledged once synced),
run up to ``UPDATES_PER_PASS`` updates, publish weights when the core has a new version, checkpoint every
``learner.checkpoint_every`` updates; every ``CREDIT_INTERVAL_S`` sync the log and ``episodes.jsonl`` and
grant credits (which acknowledge only what is durable), and at once after an actor's final status came
(``Credits.final_status``, whether training is over or not); publish metrics on their cadence. Once the
:class:`~learner.roster.Roster` says every actor is done, the final weights go out, resent until the final
evaluation is logged (:class:`~learner.roster.Ending`), then ``shutdown``, the stats and a checkpoint, and
``shutdown`` again until every other role's liveliness token is gone. ``Control("stop")`` (the episode
budget spent, the task solved) is likewise resent until every training actor is done; both are a
:class:`~learner.roster.Insist`. On a signal (SIGINT/SIGTERM) the learner checkpoints and ends without
finishing, so ``udwer run --resume`` continues; a learner started on a run directory with a checkpoint or a
log rebuilds the acknowledged state from them first (:mod:`learner.durable`).
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import torch

from learner.core import LearnerCore
from learner.files import RunFiles
from learner.inbox import Arrival, LearnerInbox, Presence
from learner.metrics import Window, learner_metrics
from learner.roster import Ending, Insist, Roster, run_stats
from learner.threads import learner_threads
from protocol.bus import Bus, run_steps
from protocol.codec import encode
from protocol.config import Config
from protocol.keys import Keys
from protocol.messages import ActorStatus, Control, EpisodeSummary, EvalResult, Metrics
from protocol.resend import Resender

log = logging.getLogger(__name__)

CREDIT_INTERVAL_S = 0.01
SHUT_DOWN = ("actor", "evaluator", "expert")
"""The roles (their liveliness tokens' role) that end on ``shutdown``."""
UPDATES_PER_PASS = 16
IDLE_S = 0.005


class Learner:
    def __init__(self, cfg: Config, bus: Bus, keys: Keys, run_dir: Path, stop: threading.Event) -> None:
        self.cfg, self.bus, self.keys, self.stop, self.clock = cfg, bus, keys, stop, bus.clock
        threads, why = learner_threads(cfg.learner.threads, cfg.logical_actors)
        torch.set_num_threads(threads)
        log.info("learner uses %d intra-op thread(s) (%s)", threads, why)
        self.core = LearnerCore.for_run(cfg)
        self.files = RunFiles(cfg, run_dir, self.core, self.clock, bus.on_death)
        self.books = self.files.books
        self.roster = Roster(self.core.ledgers, cfg.transport.departure_grace_s, self.files.recovered_statuses)
        if self.files.recovered:
            self.roster.all_departed(self.clock.now())
        self.inbox = LearnerInbox(bus, keys, cfg.transport.inbox_size, self.files.board.role_metrics)
        self.handles = [bus.serve(keys.weights_latest, lambda _key, _payload: self.weights_payload)]
        self.final = Resender(lambda payload: bus.put(keys.weights, payload), cfg.transport.resend_after_s, self.clock)
        self.finished, self.final_status_due = False, False
        self.ending: Ending | None = None
        self.stopping: Insist | None = None
        self.farewell: Insist | None = None
        self.publish_weights()
        self.handles.append(bus.announce(keys.alive("learner", 0)))
        self.next_credit = self.next_metrics = self.clock.now()
        self.window = Window(self.clock, self.core.ddqn.updates)

    def handle(self, msg: object) -> None:
        if isinstance(msg, Arrival):
            try:
                stored = self.core.ingest(msg.chunk)
            except ValueError as exc:
                log.warning("dropped: %s", exc)
                return
            if stored:
                self.files.stored(msg.chunk, msg.payload)
        elif isinstance(msg, EpisodeSummary):
            try:
                if self.books.episode(msg, self.core.replay.inserted, self.core.trust.value):
                    self.broadcast_stop("episode budget")
            except ValueError as exc:
                self.core.content_errors += 1
                log.warning("dropped: %s", exc)
        elif isinstance(msg, ActorStatus):
            if self.roster.on_status(msg):
                self.files.status(msg)
                self.final_status_due = self.final_status_due or msg.done
        elif isinstance(msg, EvalResult):
            logged, solved = self.books.evaluation(msg)
            if solved and self.cfg.run.stop_when_solved:
                self.broadcast_stop("solved")
            self.bus.put(self.keys.eval_acks, encode(self.books.ack(msg, logged)))
        elif isinstance(msg, Presence):
            self.roster.on_presence(msg.actor_id, msg.alive, self.clock.now())
            if msg.actor_id is None and self.ending is not None:
                self.ending.on_evaluator(msg.alive, self.clock.now())

    def publish_weights(self) -> None:
        msg = self.core.weights()
        self.files.published(msg)
        self.weights_payload = encode(msg)
        if msg.final:
            self.final.put(0, self.weights_payload)
        else:
            self.bus.put(self.keys.weights, self.weights_payload)

    def grant_credits(self) -> None:
        """Sync the log and ``episodes.jsonl`` first: a chunk, a summary or a final status is acknowledged
        (and a chunk's expert rows join the guidance dataset) only once it is durable."""
        self.files.sync()
        self.final_status_due = False
        for credits in self.core.credits(self.roster.running(self.clock.now()), self.books.acked(),
                                         self.roster.final_logged()):
            self.bus.put(self.keys.credits(credits.actor_id), encode(credits))

    def insist(self, command: str, reason: str, whom: str) -> Insist:
        """Put ``Control(command)`` now; the :class:`~learner.roster.Insist` that resends it."""
        resender = Resender(lambda payload: self.bus.put(self.keys.control, payload), self.cfg.transport.resend_after_s,
                            self.clock)
        resender.put(0, encode(Control(command=command, reason=reason)))
        return Insist(self.cfg.transport, self.clock.now(), resender, whom)

    def broadcast_stop(self, reason: str) -> None:
        """``stop`` to the training actors, once; resent by :meth:`insist_on_stop`."""
        if self.stopping is None:
            log.info("stop: %s", reason)
            self.stopping = self.insist("stop", reason, "training actor(s)")

    def insist_on_stop(self, now: float) -> None:
        """``stop`` resent while a training actor is not done (:meth:`Roster.done`: its final status came, or it
        has been gone for the departure grace)."""
        if self.stopping is None or self.stopping.ended is not None:
            return
        reason = self.stopping.over(now, len(self.roster.remaining(now)))
        if reason is not None:
            log.info("stop: %s (sent %d time(s))", reason, self.stopping.sent)

    def _train(self) -> bool:
        """One pass's updates; True if it ran all it may run per pass (more are probably due)."""
        before, version, every = self.core.ddqn.updates, self.core.version, self.cfg.learner.checkpoint_every
        started = self.clock.now()
        ran = self.core.train(UPDATES_PER_PASS)
        self.window.training += self.clock.now() - started
        if self.core.version != version:
            self.publish_weights()
        if self.core.ddqn.updates // every > before // every:
            self.files.checkpoint(self.core, self.roster.status.values(), background=True)
        return ran == UPDATES_PER_PASS

    def step(self) -> float | None:
        if self.farewell is not None:
            return self.say_farewell()
        if self.stop.is_set() and self.ending is None:
            self.suspend()
            return None
        self.inbox.drain(self.handle)
        now = self.clock.now()
        if self.final_status_due:
            self.grant_credits()
        self.insist_on_stop(now)
        if self.ending is not None:
            reason = "stopped" if self.stop.is_set() else self.ending.over(now, self.books.progress.final_eval is not None)
            if reason is None:
                return self.ending.pause(now)
            self.conclude(reason)
            return self.say_farewell()
        busy = self._train()
        if now >= self.next_credit:
            self.grant_credits()
            self.next_credit = now + CREDIT_INTERVAL_S
        if now >= self.next_metrics:
            self._publish_metrics(self.window.close(self.core.ddqn.updates))
            self.window = Window(self.clock, self.core.ddqn.updates)
            self.next_metrics = now + self.cfg.transport.metrics_every_s
        if not busy and self.roster.finished(now):         # the updates due first: a demonstration's training
            self.core.conclude()
            self.broadcast_stop("finished")
            self.ending = Ending(self.cfg.transport, now, self.roster.evaluator_alive, self.final)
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
        self.files.write_stats(self.stats())
        self.files.checkpoint(self.core, self.roster.status.values())

    def conclude(self, reason: str) -> None:
        """``shutdown`` to all (resent by :meth:`say_farewell`), then the stats and checkpoints on disk; the
        learner is done."""
        if self.books.progress.final_eval is None:
            log.warning("finishing without a final evaluation: %s", reason)
            self.books.discard_candidates()
        self.farewell = self.insist("shutdown", "finished", "role(s)")
        self._publish_metrics()
        self.files.final(self.core, self.roster.status.values())
        self.files.write_stats(self.stats(final=True))
        self.finished = True

    def say_farewell(self) -> float | None:
        """``shutdown`` resent while another role is still there; None once none is, the bound has passed or a
        signal came (the run is finished and on disk already)."""
        assert self.farewell is not None, "conclude() began the farewell"
        if self.stop.is_set():
            return None
        now = self.clock.now()
        reason = self.farewell.over(now, sum(self.bus.alive(self.keys.alive_all(role)) for role in SHUT_DOWN))
        if reason is None:
            return self.farewell.pause(now)
        log.info("shutdown: %s (sent %d time(s))", reason, self.farewell.sent)
        return None

    def _publish_metrics(self, rates: dict[str, float] | None = None) -> None:
        values = learner_metrics(self.core, self.books.progress, self.protocol_errors, rates)
        self.files.metrics(values)
        self.bus.put(self.keys.metrics("learner", 0), encode(Metrics(role="learner", id="0", values=values)))

    @property
    def protocol_errors(self) -> int:
        return self.inbox.protocol_errors + self.core.content_errors

    def stats(self, final: bool = False) -> dict:
        """The run's figures (:func:`learner.roster.run_stats`); ``final``: counted at the run's end."""
        extra = {**self.files.figures(), "protocol_errors": self.protocol_errors,
                 "inbox_dropped_chunks": self.inbox.dropped_chunks}
        return run_stats(self.core, self.roster, self.books.stats(self.core.version), self.files.durable, extra, final)

    def close(self) -> None:
        for handle in reversed(self.handles):
            handle.close()
        self.inbox.close()
        self.files.close()
