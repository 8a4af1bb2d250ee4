"""The learner's durable state: checkpoints of the whole core, and a log of every chunk since the last one.

Files in ``<run_dir>/checkpoints/``, numbered by generation g:

- ``state-<g>.ckpt``: the learner's state when log segment g began (it holds every chunk of the
  segments before g). The payload is a ``torch.save`` of tensors and plain data only — numpy arrays
  become ``{"__numpy__": tensor}`` — so it loads with ``torch.load(weights_only=True)``, no pickle; a
  footer ``MAGIC, u64 payload length, sha256(payload)`` catches a truncated or corrupt file, and its
  ``format_version`` (:data:`CHECKPOINT_FORMAT`) a file of another udwer's layout, refused by name rather
  than read wrong. Written atomically (temp file, fsync, rename, fsync of the directory); the newest two
  are kept.
- ``chunks-<g>.log``: records (``protocol.records``, format :data:`LOG_FORMAT`) of the chunks ingested after ``state-<g>``, in
  ingest order (``CHUNK``: the encoded chunk as it arrived), of the update count and weight
  version at each weights broadcast (``PROGRESS``) and at each recovery (``REDONE``), and of each
  actor's status as it arrived (``STATUS``; the latest of each actor is logged again at the start of
  every segment, so the segments after any checkpoint hold them all): a learner restarted after the
  actors finished still has their final counts of what they sent.

A chunk is acknowledged (``Credits.acked_seq``) only after its record is synced, so recovery — the
newest good checkpoint, then every segment from its generation on replayed through ``ingest`` —
rebuilds exactly the replay that was acknowledged. A bad checkpoint is reported and the previous one
used: the segments from its generation are kept, so the same replay comes back, with more updates to
redo. A checkpoint or segment of another format stops the recovery (``FormatError``): an older one would
be of the same format, and a replay rebuilt without it would be a wrong one.
"""

from __future__ import annotations

import hashlib
import io
import logging
import re
import struct
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, NamedTuple, cast

import numpy as np
import torch

from protocol.codec import decode
from protocol.guard import OnDeath, exit_role, guarded_thread
from protocol.messages import TransitionChunk
from protocol.records import FileFormat, RecordWriter, check_version, read_records, replace_atomically

if TYPE_CHECKING:
    from learner.core import LearnerCore

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = 2
"""The version of what a checkpoint holds (the core's state, the networks', the solved weights), in its field
:data:`FORMAT_FIELD`: bump it whenever a field of any of them is added, removed or changes meaning."""
FORMAT_FIELD = "format_version"
MAGIC = b"UDWERCK1"
FOOTER = struct.Struct("<8sQ32s")
CHUNK, PROGRESS, REDONE, STATUS = 1, 2, 3, 4
COUNTS = struct.Struct("<QQ")
LOG_FORMAT = FileFormat("udwer chunk log", 1)
"""The log segments' format (``protocol.records``): bump ``version`` whenever a record changes."""
KEEP = 2
_NAME = re.compile(r"^(state|chunks)-(\d{6})\.(ckpt|log)$")


class CheckpointError(RuntimeError):
    """A checkpoint file that is truncated, corrupt or not a udwer checkpoint."""


def to_storable(obj: Any) -> Any:
    """``obj`` with every numpy array as ``{"__numpy__": tensor}`` and numpy scalars as Python numbers."""
    if isinstance(obj, np.ndarray):
        return {"__numpy__": torch.from_numpy(np.ascontiguousarray(obj))}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: to_storable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set)):
        return type(obj)(to_storable(v) for v in obj)
    return obj


def from_storable(obj: Any) -> Any:
    """The inverse of :func:`to_storable`."""
    if isinstance(obj, dict):
        if set(obj) == {"__numpy__"}:
            return obj["__numpy__"].numpy()
        return {k: from_storable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set)):
        return type(obj)(from_storable(v) for v in obj)
    return obj


class _Hashing:
    """A write-only file that hashes what passes through it."""

    def __init__(self, out: BinaryIO) -> None:
        self.out, self.digest, self.size = out, hashlib.sha256(), 0

    def write(self, data: bytes) -> int:
        self.digest.update(data)
        self.size += len(data)
        return self.out.write(data)

    def flush(self) -> None:
        self.out.flush()


def write_checkpoint(path: Path, state: dict) -> int:
    """Write ``state`` to ``path`` atomically, with its format version and checksum; returns the file's size
    in bytes."""
    storable = to_storable({FORMAT_FIELD: CHECKPOINT_FORMAT, **state})
    sizes = []

    def fill(out: BinaryIO) -> None:
        hashing = _Hashing(out)
        torch.save(storable, cast(BinaryIO, hashing))
        out.write(FOOTER.pack(MAGIC, hashing.size, hashing.digest.digest()))
        sizes.append(hashing.size + FOOTER.size)

    replace_atomically(path, fill)
    return sizes[0]


def read_checkpoint(path: Path, unversioned: bool = False) -> dict:
    """The state in ``path``; raises :class:`CheckpointError` naming the file and what is wrong (truncated,
    corrupt), and :class:`~protocol.records.FormatError` naming the file, :data:`FORMAT_FIELD`, its value
    and the one expected for a checkpoint of another format. ``unversioned``: also take a file written
    before checkpoints had a format version (weights to play, whose layout has not changed since)."""
    data = path.read_bytes()
    if len(data) < FOOTER.size:
        raise CheckpointError(f"{path}: truncated ({len(data)} bytes, no footer)")
    magic, length, digest = FOOTER.unpack_from(data, len(data) - FOOTER.size)
    if magic != MAGIC:
        raise CheckpointError(f"{path}: no udwer checkpoint footer (truncated, or not a checkpoint)")
    payload = memoryview(data)[: len(data) - FOOTER.size]
    if length != len(payload):
        raise CheckpointError(f"{path}: payload of {len(payload)} bytes, the footer says {length}")
    if hashlib.sha256(payload).digest() != digest:
        raise CheckpointError(f"{path}: checksum mismatch (the file is corrupt)")
    try:
        state = from_storable(torch.load(io.BytesIO(payload), weights_only=True))
    except Exception as exc:  # torch raises several types for a payload it cannot read
        raise CheckpointError(f"{path}: checksum good but torch.load failed: {exc}") from exc
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: holds a {type(state).__name__}, not a udwer checkpoint")
    version = state.pop(FORMAT_FIELD, None)
    if not (unversioned and version is None):
        check_version(path, FORMAT_FIELD, version, CHECKPOINT_FORMAT)
    return state


class Recovery(NamedTuple):
    """What :meth:`DurableStore.recover` found: the checkpoint's state (None: start fresh), the chunks
    logged after it, the highest update count and weight version logged, the updates already redone
    by earlier recoveries since that checkpoint, every problem met (each a readable sentence), and the
    actors' statuses logged (encoded, in the order they came)."""

    state: dict | None
    chunks: list[bytes]
    logged_updates: int
    logged_version: int
    redone_logged: int
    problems: list[str]
    statuses: list[bytes]


class DurableStore:
    """Checkpoints and the chunk log of one learner in ``directory`` (see the module docstring)."""

    def __init__(self, directory: Path, sync: str = "fsync", on_death: OnDeath = exit_role) -> None:
        """``on_death``: what a background writer that died does (by default the learner exits; see
        :mod:`protocol.guard`)."""
        self.dir, self.sync_mode, self.on_death = directory, sync, on_death
        self.log: RecordWriter | None = None
        self.generation = 0
        self.checkpoint_bytes = 0
        self.checkpoint_seconds = 0.0
        self.checkpoints_written = 0
        self._writer: threading.Thread | None = None

    def _generations(self, kind: str) -> list[int]:
        if not self.dir.is_dir():
            return []
        found = (_NAME.match(p.name) for p in self.dir.iterdir())
        return sorted(int(m.group(2)) for m in found if m and m.group(1) == kind)

    def _state_path(self, gen: int) -> Path:
        return self.dir / f"state-{gen:06d}.ckpt"

    def _log_path(self, gen: int) -> Path:
        return self.dir / f"chunks-{gen:06d}.log"

    def recover(self) -> Recovery:
        """Read the newest good checkpoint and the log after it (:meth:`read`, setting a bad checkpoint
        aside); then open a new log segment. The temp file of a write that was cut off is deleted."""
        self.dir.mkdir(parents=True, exist_ok=True)
        for tmp in self.dir.glob("*.tmp"):
            tmp.unlink()
        recovery = self.read(set_aside=True)
        existing = self._generations("state") + self._generations("chunks")
        self.generation = max(existing, default=-1) + 1
        self.log = RecordWriter(self._log_path(self.generation), LOG_FORMAT, self.sync_mode)
        return recovery

    def read(self, set_aside: bool = False) -> Recovery:
        """The newest checkpoint that reads and every log segment from its generation on, as recovery takes
        them; :class:`~protocol.records.FormatError` for one of another format. ``set_aside``: a bad
        checkpoint is renamed ``*.bad`` (kept for inspection, never again counted among the ones to keep);
        without it nothing in the directory changes (what ``udwer run --resume`` checks before it starts
        any role, ``learner.files.RunFiles.check_formats``)."""
        problems: list[str] = []
        state, base = None, 0
        for gen in reversed(self._generations("state")):
            path = self._state_path(gen)
            try:
                state, base = read_checkpoint(path), gen
                break
            except CheckpointError as exc:
                problems.append(f"{exc}; falling back to the previous checkpoint")
                if set_aside:
                    log.error("%s; falling back to the previous checkpoint (kept as %s.bad)", exc, path.name)
                    path.replace(path.with_name(path.name + ".bad"))
        chunks, statuses, updates, version, redone = [], [], 0, 0, 0
        for gen in self._generations("chunks"):
            if gen < base:
                continue
            contents = read_records(self._log_path(gen), LOG_FORMAT)
            if contents.problem is not None:
                problems.append(contents.problem)
                if set_aside:
                    log.warning("%s (a torn last record was never acknowledged)", contents.problem)
            for record in contents.records:
                if record.kind == CHUNK:
                    chunks.append(record.payload)
                elif record.kind == PROGRESS:
                    u, v = COUNTS.unpack(record.payload)
                    updates, version = max(updates, u), max(version, v)
                elif record.kind == REDONE:
                    redone += COUNTS.unpack(record.payload)[0]
                elif record.kind == STATUS:
                    statuses.append(record.payload)
        return Recovery(state, chunks, updates, version, redone, problems, statuses)

    def log_chunk(self, payload: bytes) -> None:
        assert self.log is not None, "recover() opened the log"
        self.log.append(CHUNK, payload)

    def log_progress(self, updates: int, version: int) -> None:
        """Record the update count and the version about to be broadcast, written to the OS at once: a
        restarted learner then never publishes a version an actor has already seen."""
        assert self.log is not None, "recover() opened the log"
        self.log.append(PROGRESS, COUNTS.pack(updates, version))
        self.log.sync(durable=False)

    def log_status(self, payload: bytes) -> None:
        """An actor's status (durable with the next :meth:`sync`)."""
        assert self.log is not None, "recover() opened the log"
        self.log.append(STATUS, payload)

    def log_redone(self, updates: int) -> None:
        assert self.log is not None, "recover() opened the log"
        self.log.append(REDONE, COUNTS.pack(updates, 0))
        self.log.sync()

    def sync(self) -> bool:
        """Make every logged record durable (before the Credits that acknowledge its chunks go out)."""
        assert self.log is not None, "recover() opened the log"
        return self.log.sync()

    def checkpoint(self, state: dict, background: bool = False) -> None:
        """Write ``state`` as the next generation's checkpoint and start that generation's log; keep the
        newest two checkpoints and the log segments the older of them needs (all of them while there is
        only one checkpoint, so a bad one still leaves the whole log to rebuild from).

        ``background``: the new log segment starts now and the file is written by a thread, so the
        learner's loop goes on; ``state`` must then be a snapshot nothing else changes. Until the file
        is whole, recovery uses the previous checkpoint and replays the older segments too."""
        self.wait()
        assert self.log is not None, "recover() opened the log"
        self.log.close()
        self.generation += 1
        self.log = RecordWriter(self._log_path(self.generation), LOG_FORMAT, self.sync_mode)
        if background:
            generation = self.generation
            self._writer = guarded_thread("checkpoint-writer", lambda: self._write(generation, state), self.on_death)
            self._writer.start()
        else:
            self._write(self.generation, state)

    def _write(self, gen: int, state: dict) -> None:
        start = time.perf_counter()
        self.checkpoint_bytes = write_checkpoint(self._state_path(gen), state)
        kept = self._generations("state")[-KEEP:]
        for old in self._generations("state"):
            if old not in kept:
                self._state_path(old).unlink()
        oldest_needed = kept[0] if len(kept) == KEEP else 0
        for old in self._generations("chunks"):
            if old < oldest_needed:
                self._log_path(old).unlink()
        self.checkpoint_seconds = time.perf_counter() - start
        self.checkpoints_written += 1
        log.info("checkpoint %d: %.1f MB in %.2f s", gen, self.checkpoint_bytes / 1e6, self.checkpoint_seconds)

    def wait(self) -> None:
        """Until the checkpoint being written in the background (if any) is on disk."""
        if self._writer is not None:
            self._writer.join()
            self._writer = None

    def close(self) -> None:
        self.wait()
        if self.log is not None:
            self.log.close()
            self.log = None


def learner_state(core: LearnerCore, redone_updates: int) -> dict:
    """What a checkpoint holds: the core's whole state, and the updates redone by recoveries so far."""
    return {"core": core.state_dict(), "redone_updates": redone_updates}


def recover(core: LearnerCore, durable: DurableStore) -> tuple[bool, int, list[str], list[bytes]]:
    """Rebuild ``core`` from the newest good checkpoint and the log after it (nothing on a fresh run):
    (whether there was anything, the updates redone by recoveries in all, the problems met, the actors'
    statuses logged)."""
    recovery = durable.recover()
    recovered = recovery.state is not None or bool(recovery.chunks)
    redo, redone = rebuild(core, recovery)
    if recovered:
        log.info("recovered: %d updates from the checkpoint, %d chunks from the log, %d env steps stored; "
                 "%d updates to redo", core.ddqn.updates, len(recovery.chunks), core.replay.inserted, redo)
    if redo:
        durable.log_redone(redo)
    return recovered, redone, recovery.problems, recovery.statuses


def rebuild(core: LearnerCore, recovery: Recovery) -> tuple[int, int]:
    """Bring ``core`` (freshly built from the run's config) to the acknowledged state: the checkpoint,
    then every logged chunk through ``ingest``, in the order they were first ingested. The weight
    version goes past any version logged. Returns (updates this recovery must redo, redone in all)."""
    base, before = 0, 0
    if recovery.state is not None:
        core.load_state_dict(recovery.state["core"])
        base, before = core.ddqn.updates, int(recovery.state["redone_updates"])
    for payload in recovery.chunks:
        core.ingest(decode(payload, TransitionChunk))
    redo = max(0, recovery.logged_updates - base)
    if recovery.state is not None or recovery.chunks or recovery.logged_version:
        core.continue_versions(recovery.logged_version)
    return redo, before + recovery.redone_logged + redo
