"""An actor's journal on disk: what a restarted incarnation needs to continue where the dead one stopped.

Why a journal rather than a handshake with the learner: the learner only knows the chunks it stored, not
the ones in flight or the rows not yet chunked, so after a handshake those would be gone. The journal
holds every transition the actor has formed and every chunk and episode summary it has sent but not had
acknowledged; the new incarnation continues the chunk numbering, resends the unacknowledged chunks and
summaries (the learner drops what it already has, so nothing is stored or logged twice) and chunks the
formed rows. Only the steps still in the
n-step window when the process died never became transitions: they are lost, and counted (the learner
reports env steps taken minus transitions stored).

Records (``protocol.records``, after the format record of :data:`JOURNAL_FORMAT`: a journal of another
layout is refused by name, also by :func:`check_formats` before a resumed run starts) in
``<dir>/actor-<id>.journal`` (:func:`journal_path`):

- ``ROWS``: the transitions formed in one step, as raw rows of :func:`row_dtype`;
- ``STATE``: the actor's counters after that step (:class:`Counters`);
- ``CHUNK``: seq, the number of formed rows it took (from the front), and its encoded payload; synced
  (fsync) before the chunk is sent, so no seq is ever reused;
- ``SUMMARY``: an episode summary's seq and its encoded payload; synced (fsync) before it is sent;
- ``ACK``: every chunk below the first seq is stored by the learner, every summary below the second logged.

Step records are written to the OS at once (a kill -9 keeps them). When the file passes
``COMPACT_BYTES`` it is rewritten atomically with only what is still needed.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from protocol.messages import TRANSITION_COLUMNS, Transition
from protocol.records import FileFormat, RecordWriter, frame, read_records, replace_atomically

log = logging.getLogger(__name__)

ROWS, STATE, CHUNK, ACK, SUMMARY = 1, 2, 3, 4, 5
CHUNK_HEAD = struct.Struct("<QI")
SUMMARY_HEAD = struct.Struct("<Q")
ACK_RECORD = struct.Struct("<QQ")
COMPACT_BYTES = 16 << 20
JOURNAL_FORMAT = FileFormat("udwer actor journal", 2)
"""The journal's format (``protocol.records``): bump ``version`` whenever a record changes (a ``STATE``
record's fields, a row's columns, a journaled message's schema; 2: ``EpisodeSummary.gaps``, which a
learner of protocol 7 needs in every summary an actor resends)."""


class ActorProgress(NamedTuple):
    """An actor's own counters over all its incarnations, after its latest step."""

    steps: int
    episodes: int
    expert_steps: int
    handovers: int
    watched: int
    expert_budget_used: int
    episode_length: int
    aborted: int
    person_steps: int
    person_handovers: int


class Delivery(NamedTuple):
    """The outbox's counters: the next chunk's seq, transitions chunked, chunks resent."""

    next_seq: int
    transitions_sent: int
    resent_chunks: int


STATE_RECORD = struct.Struct(f"<{len(ActorProgress._fields) + len(Delivery._fields)}Q")


class Restored(NamedTuple):
    """A journal read back: the last counters, formed rows not yet chunked, unacknowledged chunks and
    summaries (seq → payload)."""

    progress: ActorProgress
    delivery: Delivery
    rows: list[Transition]
    unacked: dict[int, bytes]
    summaries: dict[int, bytes]


def row_dtype(obs_dim: int) -> np.dtype:
    """One transition as a fixed-size record, the fields of ``TRANSITION_COLUMNS``."""
    return np.dtype([(name, spec.dtype, (obs_dim,)) if spec.ndim == 2 else (name, spec.dtype)
                     for name, spec in TRANSITION_COLUMNS.items()])


def journal_path(directory: Path, actor_id: int) -> Path:
    """Where logical actor ``actor_id`` keeps its journal in the run's journal directory."""
    return directory / f"actor-{actor_id}.journal"


def check_formats(directory: Path, actor_ids: Iterable[int]) -> None:
    """Raise :class:`~protocol.records.FormatError` if the journal of one of ``actor_ids`` in ``directory``
    is of another format (read as a restarted actor reads it; nothing changes)."""
    for actor_id in actor_ids:
        read_records(journal_path(directory, actor_id), JOURNAL_FORMAT)


class Journal:
    """Writes one actor's journal and, at start, reads back what an earlier incarnation left
    (``restored``; None for a fresh actor)."""

    def __init__(self, path: Path, obs_dim: int) -> None:
        self.path, self.dtype = path, row_dtype(obs_dim)
        self.restored = self._read()
        self.writer = RecordWriter(path, JOURNAL_FORMAT, "fsync")
        self.progress = self.restored.progress if self.restored else None

    def _rows(self, rows: list[Transition]) -> bytes:
        return np.array([tuple(r) for r in rows], self.dtype).tobytes()

    def _read(self) -> Restored | None:
        contents = read_records(self.path, JOURNAL_FORMAT)
        if contents.problem is not None:
            log.warning("%s (the torn tail was never sent)", contents.problem)
        rows: list[Transition]
        progress, delivery, rows, unacked, summaries = None, Delivery(0, 0, 0), [], {}, {}
        for kind, payload in contents.records:
            if kind == ROWS:
                rows.extend(Transition(*record) for record in np.frombuffer(payload, self.dtype))
            elif kind == STATE:
                values = STATE_RECORD.unpack(payload)
                cut = len(ActorProgress._fields)
                progress, delivery = ActorProgress(*values[:cut]), Delivery(*values[cut:])
            elif kind == CHUNK:
                seq, taken = CHUNK_HEAD.unpack_from(payload)
                del rows[:taken]
                unacked[seq] = payload[CHUNK_HEAD.size:]
                delivery = delivery._replace(next_seq=max(delivery.next_seq, seq + 1),
                                             transitions_sent=delivery.transitions_sent + taken)
            elif kind == SUMMARY:
                summaries[SUMMARY_HEAD.unpack_from(payload)[0]] = payload[SUMMARY_HEAD.size:]
            elif kind == ACK:
                acked, acked_episodes = ACK_RECORD.unpack(payload)
                unacked = {seq: p for seq, p in unacked.items() if seq >= acked}
                summaries = {seq: p for seq, p in summaries.items() if seq >= acked_episodes}
        return None if progress is None else Restored(progress, delivery, rows, unacked, summaries)

    def rows(self, rows: list[Transition]) -> None:
        """Rows just formed (not chunked yet)."""
        if rows:
            self.writer.append(ROWS, self._rows(rows))

    def chunk(self, seq: int, taken: int, payload: bytes) -> None:
        """Chunk ``seq`` holds the first ``taken`` formed rows; durable before it is sent."""
        self.writer.append(CHUNK, CHUNK_HEAD.pack(seq, taken) + payload)
        self.writer.sync()

    def summary(self, seq: int, payload: bytes) -> None:
        """Episode summary ``seq``; durable before it is sent."""
        self.writer.append(SUMMARY, SUMMARY_HEAD.pack(seq) + payload)
        self.writer.sync()

    def step(self, progress: ActorProgress, delivery: Delivery) -> None:
        """The counters after a step; with the rows before them, handed to the OS before the next step."""
        self.progress = progress
        self.writer.append(STATE, STATE_RECORD.pack(*progress, *delivery))
        self.writer.sync(durable=False)

    def ack(self, acked_seq: int, acked_episodes: int) -> None:
        self.writer.append(ACK, ACK_RECORD.pack(acked_seq, acked_episodes))
        self.writer.sync(durable=False)

    @property
    def needs_compaction(self) -> bool:
        return self.writer.size > COMPACT_BYTES

    def compact(self, unacked: dict[int, bytes], summaries: dict[int, bytes], rows: list[Transition],
                delivery: Delivery) -> None:
        """Rewrite the journal as the unacknowledged chunks and summaries, the counters now and the rows
        not yet chunked."""
        assert self.progress is not None, "compact follows a step"
        self.writer.close()
        pieces = [JOURNAL_FORMAT.frame()]
        pieces += [frame(CHUNK, CHUNK_HEAD.pack(seq, 0) + payload) for seq, payload in sorted(unacked.items())]
        pieces += [frame(SUMMARY, SUMMARY_HEAD.pack(seq) + payload) for seq, payload in sorted(summaries.items())]
        pieces.append(frame(STATE, STATE_RECORD.pack(*self.progress, *delivery)))
        if rows:
            pieces.append(frame(ROWS, self._rows(rows)))
        replace_atomically(self.path, lambda out: out.writelines(pieces))
        self.writer = RecordWriter(self.path, JOURNAL_FORMAT, "fsync")

    def close(self) -> None:
        self.writer.close()
