"""Everything the learner keeps in its run directory, behind one object: the durable store (checkpoints and
the chunk log, :mod:`learner.durable`), the :class:`~learner.run_log.RunLog` (episodes, evaluations, the
solving weights), ``metrics.jsonl``, the TensorBoard board, the guidance dataset and ``learner_stats.json``.
Opening it on a run directory that holds a checkpoint or a log rebuilds the core's acknowledged state;
:meth:`RunFiles.check_formats` reads what that would read, and changes nothing."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from learner.board import RunBoard
from learner.durable import DurableStore, learner_state, recover, write_checkpoint
from learner.guidance_data import GUIDANCE_FORMAT, GuidanceWriter, read_guidance
from learner.run_log import RunLog
from protocol.bus import Clock
from protocol.codec import decode, encode
from protocol.config import Config
from protocol.guard import OnDeath
from protocol.messages import ActorStatus, PolicyWeights, TransitionChunk
from protocol.records import JsonLines, read_records

if TYPE_CHECKING:
    from learner.core import LearnerCore

CHECKPOINTS = "checkpoints"
GUIDANCE_FILE = "guidance.msgpack"


class RunFiles:
    @staticmethod
    def check_formats(cfg: Config, run_dir: Path) -> None:
        """Raise :class:`~protocol.records.FormatError` naming the file, the field, its value and the one
        expected if a file a learner of ``cfg`` starting on ``run_dir`` reads is of another format: the
        checkpoint and log segments its recovery takes, its guidance dataset, the datasets of
        ``run.guidance``. Read with the learner's own readers; nothing changes."""
        DurableStore(run_dir / CHECKPOINTS).read()
        if cfg.method.uses_expert:
            read_records(run_dir / GUIDANCE_FILE, GUIDANCE_FORMAT)
        read_guidance(cfg.run.guidance)

    def __init__(self, cfg: Config, run_dir: Path, core: LearnerCore, clock: Clock, on_death: OnDeath) -> None:
        """``on_death``: what the death of the background checkpoint writer does (the bus's, which fails the
        role on the bus it runs on)."""
        run_dir.mkdir(parents=True, exist_ok=True)
        self.run_dir, self.clock = run_dir, clock
        self.durable = DurableStore(run_dir / CHECKPOINTS, cfg.learner.log_sync, on_death)
        self.recovered, self.redone_updates, self.recovery_problems, statuses = recover(core, self.durable)
        self.recovered_statuses = [decode(payload, ActorStatus) for payload in statuses]
        """The actors' statuses the log held, in the order they came (a restarted learner's roster takes them up)."""
        self.board = RunBoard(run_dir / "tb", clock)
        self.books = RunLog(cfg, run_dir, core.ledgers, clock, self.board)
        self.metrics_log = JsonLines(run_dir / "metrics.jsonl")
        self.guidance = GuidanceWriter(run_dir / GUIDANCE_FILE) if cfg.method.uses_expert else None

    def stored(self, chunk: TransitionChunk, payload: bytes) -> None:
        """A chunk the core has just stored: into the log (acknowledged once synced), the board, the guidance."""
        self.durable.log_chunk(payload)
        self.board.chunk(chunk)
        if self.guidance is not None:
            self.guidance.add(chunk)

    def status(self, msg: ActorStatus) -> None:
        """An actor's status the roster took: into the log (durable with the next sync)."""
        self.durable.log_status(encode(msg))

    def published(self, msg: PolicyWeights) -> None:
        self.durable.log_progress(msg.updates, msg.version)
        self.books.remember(msg.version, msg.params)

    def sync(self) -> None:
        """Make the chunk log and ``episodes.jsonl`` durable (before the credits that acknowledge them), and
        let the guidance dataset take the expert rows that now are."""
        self.durable.sync()
        self.books.sync()
        if self.guidance is not None:
            self.guidance.write_durable()

    def metrics(self, values: dict[str, float]) -> None:
        self.metrics_log.write({"wall_time": self.clock.wall(), **values})
        self.board.learner(values)

    def checkpoint(self, core: LearnerCore, statuses: Iterable[ActorStatus], background: bool = False) -> None:
        """A checkpoint of the whole core, and ``statuses`` (each actor's latest, the roster's) logged again at
        the start of the new segment, so the segments after any checkpoint hold them all; ``background``
        while training (the loop goes on meanwhile)."""
        self.durable.sync()
        self.durable.checkpoint(learner_state(core, self.redone_updates), background)
        for msg in statuses:
            self.durable.log_status(encode(msg))
        self.durable.sync()

    def final(self, core: LearnerCore, statuses: Iterable[ActorStatus]) -> None:
        write_checkpoint(self.run_dir / CHECKPOINTS / "final.ckpt", core.ddqn.state_dict())
        self.checkpoint(core, statuses)

    def write_stats(self, stats: dict) -> None:
        (self.run_dir / "learner_stats.json").write_text(json.dumps(stats, indent=2))

    def figures(self) -> dict:
        """The files' part of the run's stats (:func:`learner.roster.run_stats`'s ``extra``)."""
        guidance = {"path": str(self.guidance.path), "rows": self.guidance.rows} if self.guidance else None
        return {"guidance": guidance, "redone_updates": self.redone_updates,
                "recovery_problems": self.recovery_problems}

    def close(self) -> None:
        self.books.close()
        self.metrics_log.close()
        self.board.close()
        if self.guidance is not None:
            self.guidance.close()
        self.durable.close()
