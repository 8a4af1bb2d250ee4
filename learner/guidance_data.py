"""Guidance datasets: every expert transition of a run, kept so that human time is never wasted.

The file (``<run_dir>/guidance.msgpack``) is a stream of msgpack ``bin`` objects, each one
:class:`~protocol.messages.TransitionChunk` encoded by the codec: the rows of one stored chunk whose
``source`` is not the agent, with every column of ``TRANSITION_COLUMNS`` (so each row keeps the
n-step return R^(k) and discount γ^k it was stored with). Reading decodes every chunk strictly; a
truncated last object (a learner killed mid-write) is dropped with a warning.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path

import msgpack

from learner.replay import AGENT
from protocol.codec import MAX_MESSAGE_BYTES, decode, encode
from protocol.messages import TRANSITION_COLUMNS, TransitionChunk

log = logging.getLogger(__name__)


def expert_rows(chunk: TransitionChunk) -> TransitionChunk | None:
    """The chunk's rows whose source is not the agent (None if there are none)."""
    keep = chunk.source != AGENT
    if not keep.any():
        return None
    return TransitionChunk(actor_id=chunk.actor_id, seq=chunk.seq,
                           **{name: getattr(chunk, name)[keep] for name in TRANSITION_COLUMNS})


class GuidanceWriter:
    """Appends the expert rows of every stored chunk to a guidance dataset."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file = path.open("ab")
        self.rows = 0

    def write(self, chunk: TransitionChunk) -> None:
        rows = expert_rows(chunk)
        if rows is None:
            return
        self._file.write(msgpack.packb(encode(rows), use_bin_type=True))
        self.rows += len(rows)

    def close(self) -> None:
        self._file.close()


def read_guidance(paths: Iterable[str | Path]) -> list[TransitionChunk]:
    """Every chunk of the given guidance datasets, in file order. Raises ProtocolError on a bad chunk."""
    chunks = []
    for path in paths:
        path = Path(path)
        with path.open("rb") as fh:
            unpacker = msgpack.Unpacker(fh, raw=False, max_buffer_size=MAX_MESSAGE_BYTES + 16)
            chunks += [decode(data, TransitionChunk) for data in unpacker]
            if unpacker.tell() != path.stat().st_size:
                log.warning("%s: truncated last chunk dropped (%d bytes)", path, path.stat().st_size - unpacker.tell())
    return chunks

