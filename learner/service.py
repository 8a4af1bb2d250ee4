"""The learner process: receive → account → replay → update → broadcast, over Zenoh.

One pass of :meth:`Learner.run`'s loop: hand every received message to its handler (chunks go
through the per-actor ledger into the replay buffer), run the updates the rate limiter allows,
publish new weights every ``weights_every`` updates, grant credits (which also acknowledge chunks),
and publish metrics. The run ends when every actor has reported ``done`` (or vanished); then the
final weights go out, the evaluation actor's final result is awaited, and ``stop`` is broadcast.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import queue
import threading
import time
from collections import OrderedDict, deque
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import zenoh

from protocol.codec import Message, encode
from protocol.config import Config
from protocol.keys import Keys
from protocol.messages import (OUTCOMES, ActorStatus, Control, Credits, EpisodeSummary, EvalResult, Metrics,
                               PolicyWeights, TransitionChunk)
from protocol.transport import Inbox

from learner.accounting import ActorLedger
from learner.checkpoint import save_checkpoint
from learner.cores import learner_threads
from learner.ddqn import DDQN
from learner.rate_limiter import RateLimiter
from learner.replay import ReplayBuffer
from learner.sampling import make_sampler, phil_priority
from learner.weighting import make_weighting

log = logging.getLogger(__name__)

CREDIT_INTERVAL_S = 0.01
RECENT_VERSIONS = 256
DEPARTURE_GRACE_S = 15.0
UPDATES_PER_PASS = 16


@dataclasses.dataclass
class Presence:
    """An actor's liveliness token appeared or went away (exit, crash, or a router outage)."""

    actor_id: int
    alive: bool


class JsonLines:
    def __init__(self, path: Path) -> None:
        self._file = path.open("a")

    def write(self, record: dict) -> None:
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def eval_record(msg: EvalResult) -> dict:
    return {"weight_version": msg.weight_version, "env_steps": msg.env_steps, "episodes": int(msg.returns.shape[0]),
            "mean_return": float(msg.returns.mean()), "std_return": float(msg.returns.std()),
            "outcomes": {k: int(v) for k, v in msg.outcomes.items()}, "final": msg.final}


class Learner:
    def __init__(self, cfg: Config, session: zenoh.Session, keys: Keys, run_dir: Path, stop: threading.Event) -> None:
        self.cfg, self.session, self.keys, self.run_dir, self.stop = cfg, session, keys, run_dir, stop
        threads, why = learner_threads(cfg.learner.threads, cfg.run.actors)
        torch.set_num_threads(threads)
        log.info("learner uses %d intra-op thread(s) (%s)", threads, why)
        probe = gym.make(cfg.run.env_id)
        obs_dim, n_actions = int(probe.observation_space.shape[0]), int(probe.action_space.n)
        probe.close()
        self.obs_dim, self.n_actions = obs_dim, n_actions
        self.content_errors = 0
        self.policy_lag = 0.0
        L = cfg.learner
        self.ddqn = DDQN(obs_dim, n_actions, cfg.network.hidden, cfg.network.dropout, L.lr, L.loss,
                         L.grad_clip, L.target_update_every, cfg.run.seed, margin=L.margin,
                         margin_weight=L.margin_weight, lr_end=L.lr * L.lr_end_ratio, lr_decay_updates=L.lr_decay_updates)
        self.replay = ReplayBuffer(L.buffer_size, obs_dim,
                                   make_weighting(cfg.run.algo, L.udwer_alpha, L.udwer_clip, L.udwer_human_share),
                                   make_sampler(cfg.run.algo, L))
        self.limiter = RateLimiter(L.updates_per_insert, L.learning_starts, L.tolerance)
        self.rng = np.random.default_rng(cfg.run.seed)
        self.ledgers = {i: ActorLedger() for i in range(cfg.run.actors)}
        self.status: dict[int, ActorStatus] = {}
        self.departed: dict[int, float] = {}
        self.evals: list[dict] = []
        self.final_eval: dict | None = None
        self.solved_at: int | None = None
        self.episodes = 0
        self.outcomes = dict.fromkeys(OUTCOMES, 0)
        self.recent_returns: deque[float] = deque(maxlen=20)
        self.expert_steps = 0
        self.version = 0
        self.weights_payload = b""
        self.recent_params: OrderedDict[int, list[np.ndarray]] = OrderedDict()
        self.solved_checkpoint: Path | None = None
        self.stop_sent = False
        self.last_loss: dict[str, float] = {}

        run_dir.mkdir(parents=True, exist_ok=True)
        self.episode_log = JsonLines(run_dir / "episodes.jsonl")
        self.eval_log = JsonLines(run_dir / "evals.jsonl")
        self.metrics_log = JsonLines(run_dir / "metrics.jsonl")

        self.inbox: queue.SimpleQueue[Message | Presence] = queue.SimpleQueue()
        root = keys.root
        self.inboxes = [Inbox(TransitionChunk, self.inbox.put, lambda m: keys.transitions(m.actor_id)),
                        Inbox(EpisodeSummary, self.inbox.put, lambda m: keys.episodes(m.actor_id)),
                        Inbox(ActorStatus, self.inbox.put, lambda m: keys.actor_status(m.actor_id)),
                        Inbox(EvalResult, self.inbox.put)]
        self.entities = [
            session.declare_subscriber(f"{root}/actor/*/transitions", self.inboxes[0]),
            session.declare_subscriber(f"{root}/actor/*/episodes", self.inboxes[1]),
            session.declare_subscriber(f"{root}/actor/*/status", self.inboxes[2]),
            session.declare_subscriber(keys.eval_results, self.inboxes[3]),
            session.liveliness().declare_subscriber(keys.alive_all("actor"), self._on_actor_liveliness),
            session.declare_queryable(keys.weights_latest, self._on_weights_query),
        ]
        self.weights_pub = session.declare_publisher(keys.weights, congestion_control=zenoh.CongestionControl.BLOCK)
        self.credit_pubs = {i: session.declare_publisher(keys.credits(i)) for i in self.ledgers}
        self.entities += [self.weights_pub, *self.credit_pubs.values()]
        self.publish_weights(final=False)
        self.entities.append(session.liveliness().declare_token(keys.alive("learner", 0)))

    # --- inputs -------------------------------------------------------------------------------

    def _on_actor_liveliness(self, sample: zenoh.Sample) -> None:
        ident = str(sample.key_expr).rsplit("/", 1)[-1]
        if ident.isdigit():
            self.inbox.put(Presence(int(ident), alive=sample.kind == zenoh.SampleKind.PUT))

    def _on_weights_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.keys.weights_latest, self.weights_payload)
        finally:
            query.drop()

    def _chunk_problem(self, msg: TransitionChunk) -> str | None:
        """What makes a well-formed chunk unusable here (it is then dropped and counted, never acked)."""
        if msg.actor_id not in self.ledgers:
            return f"unknown actor {msg.actor_id}"
        if msg.obs.shape[1] != self.obs_dim:
            return f"observations of width {msg.obs.shape[1]}, env has {self.obs_dim}"
        if max(int(msg.action.max()), int(msg.agent_action.max())) >= self.n_actions:
            return f"action index beyond the env's {self.n_actions} actions"
        return None

    def handle(self, msg: Message | Presence) -> None:
        if isinstance(msg, TransitionChunk):
            problem = self._chunk_problem(msg)
            if problem is not None:
                self.content_errors += 1
                log.warning("chunk %d of actor %d dropped: %s", msg.seq, msg.actor_id, problem)
                return
            if self.ledgers[msg.actor_id].accept(msg.seq, len(msg)):
                self.replay.add(msg)
                self.expert_steps += int(np.count_nonzero(msg.human))
                self.policy_lag = float(np.mean(self.version - msg.policy_version))
        elif isinstance(msg, EpisodeSummary):
            self.episodes += 1
            self.outcomes[msg.outcome] += 1
            self.recent_returns.append(msg.ret)
            self.episode_log.write({**{k: getattr(msg, k) for k in msg.SCHEMA}, "learner_env_steps": self.replay.inserted,
                                    "wall_time": time.time()})
            if 0 < self.cfg.run.max_episodes <= self.episodes:
                self.broadcast_stop("episode budget")
        elif isinstance(msg, ActorStatus):
            if msg.actor_id in self.ledgers:
                self.status[msg.actor_id] = msg
        elif isinstance(msg, EvalResult):
            self._on_eval(msg)
        elif isinstance(msg, Presence):
            if msg.alive:
                self.departed.pop(msg.actor_id, None)
            else:
                self.departed.setdefault(msg.actor_id, time.monotonic())

    def _on_eval(self, msg: EvalResult) -> None:
        record = eval_record(msg)
        self.eval_log.write(record)
        if msg.final:
            self.final_eval = record
        else:
            self.evals.append(record)
        solved = record["episodes"] >= self.cfg.eval.episodes and record["mean_return"] >= self.cfg.run.solve_threshold
        if solved and self.solved_at is None:
            self.solved_at = record["env_steps"]
            log.info("solved at %d env steps (mean %.1f over %d episodes)", self.solved_at, record["mean_return"],
                     record["episodes"])
            self._save_solved(msg.weight_version, record)
            if self.cfg.run.stop_when_solved:
                self.broadcast_stop("solved")

    def _save_solved(self, version: int, record: dict) -> None:
        """Keep the weights that solved the task: training goes on and DQN's greedy policy swings."""
        params = self.recent_params.get(version)
        if params is None:
            log.warning("weights v%d that solved the task are no longer held; not saved", version)
            return
        self.solved_checkpoint = self.run_dir / "checkpoints" / "solved.pt"
        save_checkpoint(self.solved_checkpoint, {"params": [torch.from_numpy(p) for p in params],
                                                 "dropout": self.cfg.network.dropout, "eval": record})

    # --- outputs ------------------------------------------------------------------------------

    def publish_weights(self, final: bool) -> None:
        params = self.ddqn.online.export()
        msg = PolicyWeights(version=self.version, env_steps=self.replay.inserted, updates=self.ddqn.updates,
                            dropout=self.cfg.network.dropout, params=params, final=final)
        self.recent_params[self.version] = params
        while len(self.recent_params) > RECENT_VERSIONS:
            self.recent_params.popitem(last=False)
        self.weights_payload = encode(msg)
        self.weights_pub.put(self.weights_payload)

    def grant_credits(self) -> None:
        """Share the rate limiter's slack among the actors still running; each may also run the n − 1
        steps whose transitions wait in its n-step window (not stored yet, never flushed while it waits)."""
        slack = max(0, self.limiter.insert_allowance(self.ddqn.updates) - self.replay.inserted)
        running = [i for i in self.ledgers if not self._done(i)] or list(self.ledgers)
        share = -(-slack // len(running))
        window = self.cfg.learner.n_step - 1
        for actor_id, ledger in self.ledgers.items():
            allowed = ledger.stored + share + window
            self.credit_pubs[actor_id].put(encode(Credits(actor_id=actor_id, allowed_steps=allowed,
                                                          acked_seq=ledger.contiguous)))

    def broadcast_stop(self, reason: str) -> None:
        if not self.stop_sent:
            self.session.put(self.keys.control, encode(Control(command="stop", reason=reason)))
            self.stop_sent = True

    @property
    def protocol_errors(self) -> int:
        return sum(i.errors for i in self.inboxes) + self.content_errors

    def metrics(self, updates_per_s: float) -> dict[str, float]:
        values = {"env_steps": self.replay.inserted, "episodes": self.episodes, "expert_steps": self.expert_steps,
                  "expert_share": self.expert_steps / max(self.replay.inserted, 1),
                  "recent_return": float(np.mean(self.recent_returns)) if self.recent_returns else 0.0,
                  "updates": self.ddqn.updates, "updates_per_s": updates_per_s, "weight_version": self.version,
                  "replay_human_fraction": self.replay.human_fraction, "protocol_errors": self.protocol_errors,
                  "policy_lag": self.policy_lag,
                  "last_eval": self.evals[-1]["mean_return"] if self.evals else 0.0, **self.last_loss}
        return values

    # --- loop ---------------------------------------------------------------------------------

    def _done(self, actor_id: int) -> bool:
        """The actor reported done, or has been gone for DEPARTURE_GRACE_S (a router outage is shorter)."""
        status = self.status.get(actor_id)
        now = time.monotonic()
        return status is not None and status.done or now - self.departed.get(actor_id, now) >= DEPARTURE_GRACE_S

    def _actors_finished(self) -> bool:
        return all(self._done(i) for i in self.ledgers)

    def _drain(self, timeout: float) -> None:
        try:
            self.handle(self.inbox.get(timeout=timeout) if timeout > 0 else self.inbox.get_nowait())
            while True:
                self.handle(self.inbox.get_nowait())
        except queue.Empty:
            pass

    def _train(self) -> None:
        L = self.cfg.learner
        due = min(UPDATES_PER_PASS, self.limiter.updates_due(self.replay.inserted, self.ddqn.updates))
        per_draw = 1 if self.replay.sampler.prioritized else max(due, 1)
        for start in range(due):
            if start % per_draw == 0:
                batches = iter(self.replay.sample_many(L.batch_size, min(per_draw, due - start), self.rng,
                                                       self.ddqn.updates))
            batch = next(batches)
            result = self.ddqn.update(batch)
            if self.replay.sampler.prioritized:
                self.replay.sampler.update(batch.index, phil_priority(result.td_abs, result.advantage, batch.human,
                                                                      L.phil_adv_clip))
            self.last_loss = result.stats
            if self.ddqn.updates % L.weights_every == 0:
                self.version += 1
                self.publish_weights(final=False)
            if self.ddqn.updates % L.checkpoint_every == 0:
                save_checkpoint(self.run_dir / "checkpoints" / "latest.pt", self.ddqn.state_dict())

    def run(self) -> None:
        next_credit = next_metrics = time.monotonic()
        window_start, window_updates = time.monotonic(), 0
        while not self.stop.is_set() and not self._actors_finished():
            due = self.limiter.updates_due(self.replay.inserted, self.ddqn.updates)
            self._drain(timeout=0 if due else 0.005)
            self._train()
            now = time.monotonic()
            if now >= next_credit:
                self.grant_credits()
                next_credit = now + CREDIT_INTERVAL_S
            if now >= next_metrics:
                rate = (self.ddqn.updates - window_updates) / max(now - window_start, 1e-6)
                window_start, window_updates = now, self.ddqn.updates
                self._publish_metrics(rate)
                next_metrics = now + self.cfg.transport.metrics_every_s
        self.finish()

    def _publish_metrics(self, rate: float) -> None:
        values = self.metrics(rate)
        self.metrics_log.write({"wall_time": time.time(), **values})
        self.session.put(self.keys.metrics("learner", 0), encode(Metrics(role="learner", id="0", values=values)))

    def finish(self) -> None:
        """Final weights → final evaluation → ``shutdown`` to all → stats and checkpoint on disk.

        The final weights are published again every few seconds until the evaluator answers (a put
        can be lost); an evaluator gone for longer than DEPARTURE_GRACE_S is not waited for.
        """
        self.version += 1
        self.broadcast_stop("finished")
        evaluator = self.keys.alive("evaluator", "eval")
        deadline = time.monotonic() + 900.0
        last_seen = time.monotonic()
        while self.final_eval is None and time.monotonic() < deadline and not self.stop.is_set():
            self.publish_weights(final=True)
            for _ in range(5):
                if any(r.ok is not None for r in self.session.liveliness().get(evaluator, timeout=0.5)):
                    last_seen = time.monotonic()
                self._drain(timeout=0.5)
                if self.final_eval is not None:
                    break
            if time.monotonic() - last_seen > DEPARTURE_GRACE_S:
                log.warning("no evaluator; finishing without a final evaluation")
                break
        self.session.put(self.keys.control, encode(Control(command="shutdown", reason="finished")))
        self._publish_metrics(0.0)
        save_checkpoint(self.run_dir / "checkpoints" / "final.pt", self.ddqn.state_dict())
        (self.run_dir / "learner_stats.json").write_text(json.dumps(self.stats(), indent=2))

    def stats(self) -> dict:
        sent = {i: s.transitions_sent for i, s in self.status.items()}
        stored = sum(ledger.stored for ledger in self.ledgers.values())
        lost = sum(max(n - self.ledgers[i].stored, 0) for i, n in sent.items())
        return {
            "env_steps": self.replay.inserted, "expert_steps": self.expert_steps, "episodes": self.episodes,
            "outcomes": self.outcomes,
            "transitions": {"sent": sum(sent.values()), "stored": stored, "lost": lost,
                            "duplicated": sum(ledger.duplicates for ledger in self.ledgers.values()),
                            "gaps": sum(ledger.gaps for ledger in self.ledgers.values()),
                            "resent_chunks": sum(s.resent_chunks for s in self.status.values())},
            "actors": {str(i): {"done": (s := self.status.get(i)) is not None and s.done,
                                "departed": i in self.departed,
                                "weight_versions": s.weight_versions if s else 0,
                                "expert_timeouts": s.expert_timeouts if s else 0} for i in self.ledgers},
            "learner_protocol_errors": self.protocol_errors,
            "weight_version": self.version, "learner_updates": self.ddqn.updates,
            "evals": self.evals, "final_eval": self.final_eval, "solved_at_env_steps": self.solved_at,
            "solved_checkpoint": str(self.solved_checkpoint) if self.solved_checkpoint else None,
        }

    def close(self) -> None:
        for entity in reversed(self.entities):
            entity.undeclare()
        for log_file in (self.episode_log, self.eval_log, self.metrics_log):
            log_file.close()
