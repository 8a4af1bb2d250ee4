"""The learner process's Zenoh shell: it only moves messages between the bus and the learner core.

One pass of :meth:`Learner.run`'s loop: hand every received message to its handler (chunks go to
:class:`LearnerCore` and, when new, to the durable log; episode summaries and evaluations to the
:class:`~learner.run_log.RunLog`, an evaluation acknowledged by the reply to the evaluator's query once
it is synced), run the updates the rate limiter allows,
publish new weights when the core says they are due, sync the log and ``episodes.jsonl`` and then grant
credits (which acknowledge only what is durable: chunks and episode summaries), checkpoint every
``learner.checkpoint_every`` updates, and publish metrics. The run ends when every actor has reported
``done`` (or vanished); then the final weights go out, the evaluation actor's final result is awaited,
and ``shutdown`` is broadcast. On SIGINT/SIGTERM the learner checkpoints and exits without finishing, so
``udwer run --resume`` continues; a learner started on a run directory with a checkpoint or a log
rebuilds the acknowledged state from them first (:mod:`learner.durable`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import queue
import threading
import time
from pathlib import Path
from typing import NamedTuple

import torch
import zenoh

from learner.core import LearnerCore
from learner.durable import DurableStore, learner_state, rebuild, write_checkpoint
from learner.guidance_data import GuidanceWriter, read_guidance
from learner.run_log import RunLog
from learner.threads import learner_threads
from protocol.codec import Message, encode
from protocol.config import Config
from protocol.envs import env_facts
from protocol.keys import Keys
from protocol.messages import ActorStatus, Control, EpisodeSummary, EvalAck, EvalResult, Metrics, TransitionChunk
from protocol.records import JsonLines
from protocol.transport import Inbox, QueryInbox

log = logging.getLogger(__name__)

CREDIT_INTERVAL_S = 0.01
UPDATES_PER_PASS = 16


class Arrival(NamedTuple):
    """A chunk as decoded and the bytes it came in (the durable log keeps those)."""

    chunk: TransitionChunk
    payload: bytes


@dataclasses.dataclass
class Presence:
    """An actor's liveliness token appeared or went away (exit, crash, or a router outage)."""

    actor_id: int
    alive: bool


@dataclasses.dataclass
class EvalDelivery:
    """An evaluation the evaluator asked the learner to log; the reply to ``query`` is its acknowledgement."""

    result: EvalResult
    query: zenoh.Query


class Window:
    """One metrics interval of the loop: its updates, its time in updates, the process's CPU time."""

    def __init__(self, updates: int) -> None:
        self.updates, self.training = updates, 0.0
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def close(self, updates: int) -> dict[str, float]:
        """``updates_per_s``; ``train_share``: the share of the interval spent in updates (the rest waits for
        data, moves messages, syncs); ``cpu_share``: CPU time the process got per second of it (below
        ``train_share`` when the machine's other processes take the learner's core)."""
        wall = max(time.perf_counter() - self.wall, 1e-6)
        return {"updates_per_s": (updates - self.updates) / wall, "train_share": self.training / wall,
                "cpu_share": (time.process_time() - self.cpu) / wall}


class Learner:
    def __init__(self, cfg: Config, session: zenoh.Session, keys: Keys, run_dir: Path, stop: threading.Event) -> None:
        self.cfg, self.session, self.keys, self.run_dir, self.stop = cfg, session, keys, run_dir, stop
        threads, why = learner_threads(cfg.learner.threads, cfg.logical_actors)
        torch.set_num_threads(threads)
        log.info("learner uses %d intra-op thread(s) (%s)", threads, why)
        env = env_facts(cfg.run.env_id)
        self.core = LearnerCore(cfg, env.obs_dim, env.n_actions)
        for chunk in read_guidance(cfg.run.guidance):
            self.core.preload(chunk)
        if cfg.run.guidance:
            log.info("preloaded %d expert rows from %s", self.core.preloaded_expert_rows, ", ".join(cfg.run.guidance))
        self.status: dict[int, ActorStatus] = {}
        self.departed: dict[int, float] = {}
        self.weights_payload = b""
        self.stop_sent = False

        run_dir.mkdir(parents=True, exist_ok=True)
        self.durable = DurableStore(run_dir / "checkpoints", cfg.learner.log_sync)
        self._recover()
        self.books = RunLog(cfg, run_dir, self.core.ledgers)
        self.metrics_log = JsonLines(run_dir / "metrics.jsonl")
        self.guidance = GuidanceWriter(run_dir / "guidance.msgpack") if cfg.method.uses_expert else None

        if self.recovered:
            now = time.monotonic()
            self.departed = {i: now for i in self.core.ledgers}
        self.inbox: queue.SimpleQueue[Arrival | Message | Presence] = queue.SimpleQueue()
        self.chunk_slots = threading.BoundedSemaphore(cfg.transport.inbox_size)
        self.dropped_chunks = 0
        self.inboxes = [Inbox(TransitionChunk, self._offer, lambda m: keys.transitions(m.actor_id), raw=True),
                        Inbox(EpisodeSummary, self.inbox.put, lambda m: keys.episodes(m.actor_id)),
                        Inbox(ActorStatus, self.inbox.put, lambda m: keys.actor_status(m.actor_id)),
                        QueryInbox(EvalResult, lambda result, query: self.inbox.put(EvalDelivery(result, query)))]
        self.entities = [
            session.declare_subscriber(keys.transitions("*"), self.inboxes[0]),
            session.declare_subscriber(keys.episodes("*"), self.inboxes[1]),
            session.declare_subscriber(keys.actor_status("*"), self.inboxes[2]),
            session.declare_queryable(keys.eval_results, self.inboxes[3]),
            session.liveliness().declare_subscriber(keys.alive_all("actor"), self._on_actor_liveliness, history=True),
            session.declare_queryable(keys.weights_latest, self._on_weights_query),
        ]
        self.weights_pub = session.declare_publisher(keys.weights, congestion_control=zenoh.CongestionControl.BLOCK)
        self.credit_pubs = {i: session.declare_publisher(keys.credits(i)) for i in self.core.ledgers}
        self.entities += [self.weights_pub, *self.credit_pubs.values()]
        self.publish_weights(final=False)
        self.entities.append(session.liveliness().declare_token(keys.alive("learner", 0)))

    # --- durability ---------------------------------------------------------------------------

    def _recover(self) -> None:
        """Rebuild the core from the newest good checkpoint and the log after it (nothing on a fresh run)."""
        recovery = self.durable.recover()
        self.recovery_problems = recovery.problems
        self.recovered = recovery.state is not None or bool(recovery.chunks)
        redo, self.redone_updates = rebuild(self.core, recovery)
        if self.recovered:
            log.info("recovered: %d updates from the checkpoint, %d chunks from the log, %d env steps stored; "
                     "%d updates to redo", self.core.ddqn.updates, len(recovery.chunks), self.core.replay.inserted,
                     redo)
        if redo:
            self.durable.log_redone(redo)

    def checkpoint(self, background: bool = False) -> None:
        """A checkpoint of the whole core; ``background`` while training (the loop goes on meanwhile)."""
        self.durable.sync()
        self.durable.checkpoint(learner_state(self.core, self.redone_updates), background)

    # --- inputs -------------------------------------------------------------------------------

    def _offer(self, chunk: TransitionChunk, payload: bytes) -> None:
        """A chunk for the loop; with ``transport.inbox_size`` chunks already waiting it is dropped and
        counted (its actor resends it). Other messages, a few per second, are never held up: a Zenoh
        callback thread must not block."""
        if not self.chunk_slots.acquire(blocking=False):
            self.dropped_chunks += 1
            return
        self.inbox.put(Arrival(chunk, payload))

    def _on_actor_liveliness(self, sample: zenoh.Sample) -> None:
        ident = str(sample.key_expr).rsplit("/", 1)[-1]
        if ident.isdigit():
            self.inbox.put(Presence(int(ident), alive=sample.kind == zenoh.SampleKind.PUT))

    def _on_weights_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.keys.weights_latest, self.weights_payload)
        finally:
            query.drop()

    def handle(self, msg: Arrival | Message | Presence) -> None:
        if isinstance(msg, Arrival):
            self.chunk_slots.release()
            try:
                stored = self.core.ingest(msg.chunk)
                if stored:
                    self.durable.log_chunk(msg.payload)
            except ValueError as exc:
                log.warning("dropped: %s", exc)
            else:
                if stored and self.guidance is not None:
                    self.guidance.add(msg.chunk)
        elif isinstance(msg, EpisodeSummary):
            try:
                if self.books.episode(msg, self.core.replay.inserted):
                    self.broadcast_stop("episode budget")
            except ValueError as exc:
                self.core.content_errors += 1
                log.warning("dropped: %s", exc)
        elif isinstance(msg, ActorStatus):
            if msg.actor_id in self.core.ledgers:
                self.status[msg.actor_id] = msg
        elif isinstance(msg, EvalDelivery):
            try:
                logged, solved = self.books.evaluation(msg.result)
                if solved and self.cfg.run.stop_when_solved:
                    self.broadcast_stop("solved")
                msg.query.reply(self.keys.eval_results, encode(EvalAck(*msg.result.identity, duplicate=not logged)))
            finally:
                msg.query.drop()
        elif isinstance(msg, Presence):
            if msg.alive:
                self.departed.pop(msg.actor_id, None)
            else:
                self.departed.setdefault(msg.actor_id, time.monotonic())

    # --- outputs ------------------------------------------------------------------------------

    def publish_weights(self, final: bool) -> None:
        msg = self.core.weights(final)
        self.durable.log_progress(msg.updates, msg.version)
        self.books.remember(msg.version, msg.params)
        self.weights_payload = encode(msg)
        self.weights_pub.put(self.weights_payload)

    def grant_credits(self) -> None:
        """Sync the log and ``episodes.jsonl`` first: a chunk or a summary is acknowledged (and a chunk's
        expert rows join the guidance dataset) only once it is durable."""
        self.durable.sync()
        self.books.sync()
        if self.guidance is not None:
            self.guidance.write_durable()
        running = [i for i in self.core.ledgers if not self._done(i)] or list(self.core.ledgers)
        for credits in self.core.credits(running, self.books.acked()):
            self.credit_pubs[credits.actor_id].put(encode(credits))

    def broadcast_stop(self, reason: str) -> None:
        if not self.stop_sent:
            self.session.put(self.keys.control, encode(Control(command="stop", reason=reason)))
            self.stop_sent = True

    @property
    def protocol_errors(self) -> int:
        return sum(i.errors for i in self.inboxes) + self.core.content_errors

    def metrics(self, rates: dict[str, float]) -> dict[str, float]:
        core, progress = self.core, self.books.progress
        inserted = core.replay.inserted
        return {"env_steps": inserted, "episodes": progress.episodes, "expert_steps": core.expert_steps,
                "expert_share": core.expert_steps / max(inserted, 1), "recent_return": progress.recent_return,
                "updates": core.ddqn.updates, **rates, "weight_version": core.version,
                "replay_expert_fraction": core.replay.expert_fraction, "protocol_errors": self.protocol_errors,
                "policy_lag": core.policy_lag,
                "last_eval": progress.evals[-1]["mean_return"] if progress.evals else 0.0,
                "evaluations": len(progress.evals), **core.last_stats}

    # --- loop ---------------------------------------------------------------------------------

    def _done(self, actor_id: int) -> bool:
        """The actor reported done, or has been gone for ``transport.departure_grace_s`` (a router
        outage is shorter)."""
        status = self.status.get(actor_id)
        now = time.monotonic()
        gone = now - self.departed.get(actor_id, now) >= self.cfg.transport.departure_grace_s
        return status is not None and status.done or gone

    def _actors_finished(self) -> bool:
        return all(self._done(i) for i in self.core.ledgers)

    def _drain(self, timeout: float) -> None:
        try:
            self.handle(self.inbox.get(timeout=timeout) if timeout > 0 else self.inbox.get_nowait())
            while True:
                self.handle(self.inbox.get_nowait())
        except queue.Empty:
            pass

    def _train(self) -> bool:
        """One pass's updates; True if it ran all it may run per pass (more are probably due)."""
        before, version, every = self.core.ddqn.updates, self.core.version, self.cfg.learner.checkpoint_every
        ran = self.core.train(UPDATES_PER_PASS)
        if self.core.version != version:
            self.publish_weights(final=False)
        if self.core.ddqn.updates // every > before // every:
            self.checkpoint(background=True)
        return ran == UPDATES_PER_PASS

    def run(self) -> bool:
        """Train until every actor is done, then finish the run (True), or until ``stop`` and suspend (False)."""
        next_credit = next_metrics = time.monotonic()
        window = Window(self.core.ddqn.updates)
        busy = False
        while not self.stop.is_set() and not self._actors_finished():
            self._drain(timeout=0 if busy else 0.005)
            started = time.perf_counter()
            busy = self._train()
            window.training += time.perf_counter() - started
            now = time.monotonic()
            if now >= next_credit:
                self.grant_credits()
                next_credit = now + CREDIT_INTERVAL_S
            if now >= next_metrics:
                self._publish_metrics(window.close(self.core.ddqn.updates))
                window = Window(self.core.ddqn.updates)
                next_metrics = now + self.cfg.transport.metrics_every_s
        if self.stop.is_set():
            self.suspend()
            return False
        self.finish()
        return True

    def suspend(self) -> None:
        """Interrupted (SIGINT/SIGTERM): write the stats so far, then checkpoint; the run can be resumed.

        The stats go first: they are small, and the launcher kills a role still running 4 s after its
        SIGTERM; a checkpoint cut off there leaves the previous one and the log whole."""
        self._publish_metrics()
        (self.run_dir / "learner_stats.json").write_text(json.dumps(self.stats(), indent=2))
        self.checkpoint()

    def _publish_metrics(self, rates: dict[str, float] | None = None) -> None:
        values = self.metrics(rates or {"updates_per_s": 0.0, "train_share": 0.0, "cpu_share": 0.0})
        self.metrics_log.write({"wall_time": time.time(), **values})
        self.session.put(self.keys.metrics("learner", 0), encode(Metrics(role="learner", id="0", values=values)))

    def finish(self) -> None:
        """Final weights → final evaluation → ``shutdown`` to all → stats and checkpoint on disk.

        The final weights are published again every few seconds until the evaluator answers (a put
        can be lost); an evaluator gone for longer than ``transport.departure_grace_s`` is not waited for.
        """
        self.core.version += 1
        self.broadcast_stop("finished")
        t = self.cfg.transport
        evaluator = self.keys.alive("evaluator", "eval")
        deadline = time.monotonic() + t.final_eval_timeout_s
        last_seen = time.monotonic()
        while self.books.progress.final_eval is None and time.monotonic() < deadline and not self.stop.is_set():
            self.publish_weights(final=True)
            for _ in range(5):
                if any(r.ok is not None for r in self.session.liveliness().get(evaluator, timeout=0.5)):
                    last_seen = time.monotonic()
                self._drain(timeout=0.5)
                if self.books.progress.final_eval is not None:
                    break
            if time.monotonic() - last_seen > t.departure_grace_s:
                log.warning("no evaluator; finishing without a final evaluation")
                break
        self.session.put(self.keys.control, encode(Control(command="shutdown", reason="finished")))
        self._publish_metrics()
        write_checkpoint(self.run_dir / "checkpoints" / "final.ckpt", self.core.ddqn.state_dict())
        self.checkpoint()
        (self.run_dir / "learner_stats.json").write_text(json.dumps(self.stats(final=True), indent=2))

    def stats(self, final: bool = False) -> dict:
        """The run's figures. ``lost``: env steps an actor took whose transitions were never stored (a
        crashed actor's n-step window; anything unacknowledged at the end). ``duplicated``: rows stored
        twice, counted in the replay itself at the end (``final``); ``resends_dropped``: chunks that
        arrived again and were dropped as duplicates. ``episode_summaries``: the episodes the actors
        finished (not aborted), those logged, and resent summaries dropped as already logged;
        ``eval_results`` likewise for the evaluations in ``evals.jsonl``."""
        ledgers = self.core.ledgers
        sent = {i: s.transitions_sent for i, s in self.status.items()}
        lost = sum(max(s.env_steps - ledgers[i].stored, 0) for i, s in self.status.items())
        books, durable = self.books.stats(), self.durable
        return {
            "env_steps": self.core.replay.inserted, "expert_steps": self.core.expert_steps,
            "steps_by_source": dict(self.core.steps_by_source), "episodes": books["episodes"],
            "preloaded_expert_rows": self.core.preloaded_expert_rows,
            "guidance": {"path": str(self.guidance.path), "rows": self.guidance.rows} if self.guidance else None,
            "outcomes": books["outcomes"],
            "transitions": {"sent": sum(sent.values()), "stored": sum(ledger.stored for ledger in ledgers.values()),
                            "lost": lost, "duplicated": self.core.replay.repeated_rows() if final else 0,
                            "resends_dropped": sum(ledger.duplicates for ledger in ledgers.values()),
                            "gaps": sum(ledger.gaps for ledger in ledgers.values()),
                            "resent_chunks": sum(s.resent_chunks for s in self.status.values()),
                            "inbox_dropped_chunks": self.dropped_chunks},
            "episode_summaries": {"finished": sum(s.episodes - s.aborted for s in self.status.values()),
                                  "logged": books["episodes"],
                                  "resends_dropped": self.books.ledgers.duplicates},
            "actor_env_steps": sum(s.env_steps for s in self.status.values()),
            "aborted": sum(s.aborted for s in self.status.values()),
            "redone_updates": self.redone_updates, "recovery_problems": self.recovery_problems,
            "checkpoint": {"written": durable.checkpoints_written, "last_bytes": durable.checkpoint_bytes,
                           "last_seconds": round(durable.checkpoint_seconds, 3)},
            "actors": {str(i): {"done": (s := self.status.get(i)) is not None and s.done,
                                "departed": i in self.departed,
                                "weight_versions": s.weight_versions if s else 0,
                                "expert_timeouts": s.expert_timeouts if s else 0} for i in ledgers},
            "learner_protocol_errors": self.protocol_errors,
            "weight_version": self.core.version, "learner_updates": self.core.ddqn.updates,
            **{k: books[k] for k in ("eval_results", "evals", "final_eval", "solved_at_env_steps", "solve_threshold",
                                     "solved_checkpoint")},
        }

    def close(self) -> None:
        for entity in reversed(self.entities):
            entity.undeclare()
        for log_file in (self.books, self.metrics_log, *([self.guidance] if self.guidance else [])):
            log_file.close()
        self.durable.close()
