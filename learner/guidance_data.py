"""Guidance datasets: every expert transition of a run, kept so that human time is never wasted.

The file (``<run_dir>/guidance.msgpack``) holds checksummed records (``protocol.records``), each one
:class:`~protocol.messages.TransitionChunk` encoded by the codec: the rows of one stored chunk whose
``source`` is not the agent, with every column of ``TRANSITION_COLUMNS`` (so each row keeps the
n-step return R^(k) and discount γ^k it was stored with). Reading decodes every chunk strictly; a torn
last record (a learner killed mid-write) is dropped with a warning, and a restarted learner cuts it off
before it appends.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path

from learner.replay import AGENT
from protocol.codec import ProtocolError, decode, encode
from protocol.messages import TRANSITION_COLUMNS, TransitionChunk
from protocol.records import FileFormat, RecordWriter, read_records

GUIDANCE = 1
GUIDANCE_FORMAT = FileFormat("udwer guidance dataset", 1)
"""The dataset's format (``protocol.records``); its chunks also carry the codec's protocol version."""

log = logging.getLogger(__name__)


def expert_rows(chunk: TransitionChunk) -> TransitionChunk | None:
    """The chunk's rows whose source is not the agent (None if there are none)."""
    keep = chunk.source != AGENT
    if not keep.any():
        return None
    return TransitionChunk(actor_id=chunk.actor_id, seq=chunk.seq,
                           **{name: getattr(chunk, name)[keep] for name in TRANSITION_COLUMNS})


class GuidanceWriter:
    """Appends the expert rows of stored chunks to a guidance dataset, one checksummed record per chunk.

    Rows are handed over with :meth:`add` and written by :meth:`write_durable` once the learner's log
    holds their chunks, so a chunk lost in a crash and resent by its actor is never written twice.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._writer = RecordWriter(path, GUIDANCE_FORMAT, "flush")
        self._pending: list[TransitionChunk] = []
        self.rows = 0

    def add(self, chunk: TransitionChunk) -> None:
        rows = expert_rows(chunk)
        if rows is not None:
            self._pending.append(rows)

    def write_durable(self) -> None:
        for rows in self._pending:
            self._writer.append(GUIDANCE, encode(rows))
            self.rows += len(rows)
        self._pending.clear()
        self._writer.sync()

    def close(self) -> None:
        """Write what is pending (the learner closes after its final sync) and close the file."""
        self.write_durable()
        self._writer.close()


def read_guidance(paths: Iterable[str | Path]) -> list[TransitionChunk]:
    """Every chunk of the given guidance datasets, in file order. Raises ProtocolError on a bad chunk;
    a torn or corrupt tail (a learner killed mid-write) is dropped with a warning."""
    chunks = []
    for path in paths:
        contents = read_records(Path(path), GUIDANCE_FORMAT)
        if contents.problem is not None and not contents.records:
            raise ProtocolError(f"not a guidance dataset: {contents.problem}")
        if contents.problem is not None:
            log.warning("%s", contents.problem)
        chunks += [decode(record.payload, TransitionChunk) for record in contents.records if record.kind == GUIDANCE]
    return chunks
