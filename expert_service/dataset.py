"""Every answer the expert gives, appended to ``<run_dir>/expert/<expert_id>.msgpack`` and loadable again.

The file is a stream of msgpack records, one per answer, each handed to the OS as it is written, so a
crash of the process loses none; a restarted expert (or a resumed run) appends to it, after cutting off
a record torn by a crash mid-write.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import msgpack
import numpy as np

from expert_service.backends import Answer
from protocol.messages import InterventionRequest


class ExpertDataset(NamedTuple):
    actor_id: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    obs: np.ndarray
    agent_action: np.ndarray
    b: np.ndarray
    action: np.ndarray
    intervene: np.ndarray
    wall_time: np.ndarray
    source: np.ndarray
    latency_s: np.ndarray

    def __len__(self) -> int:
        return int(self.action.shape[0])


def whole_records_bytes(path: Path) -> int:
    """How many leading bytes of an answer file are whole records."""
    unpacker = msgpack.Unpacker(raw=False)
    unpacker.feed(path.read_bytes())
    good = 0
    try:
        for _ in unpacker:
            good = unpacker.tell()
    except msgpack.UnpackException:
        pass
    return good


class AnswerRecorder:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        if path.exists():
            with path.open("r+b") as fh:
                fh.truncate(whole_records_bytes(path))
        self._file = path.open("ab")
        self.count = 0

    def record(self, request: InterventionRequest, answer: Answer, wall_time: float) -> None:
        """One answer: the state, who answered (``answer.source``: a person is "human", a fallback program
        its name, and "agent" when the agent's own action stands) and how long the actor waited for it."""
        self._file.write(msgpack.packb([request.actor_id, request.episode, request.step,
                                        request.obs.astype(np.float32).tobytes(), request.agent_action,
                                        request.b, answer.action, answer.intervene, wall_time,
                                        answer.source, answer.latency_s]))
        self.count += 1
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def load_dataset(path: str | Path) -> ExpertDataset:
    """Read an answer file (or every ``*.msgpack`` in a directory) into arrays."""
    path = Path(path)
    files = sorted(path.glob("*.msgpack")) if path.is_dir() else [path]
    rows: list[list[Any]] = []
    for file in files:
        with file.open("rb") as fh:
            rows.extend(msgpack.Unpacker(fh, raw=False))
    cols = list(zip(*rows)) if rows else [()] * 11
    obs = [np.frombuffer(o, np.float32) for o in cols[3]]
    return ExpertDataset(
        actor_id=np.asarray(cols[0], np.int64), episode=np.asarray(cols[1], np.int64),
        step=np.asarray(cols[2], np.int64), obs=np.stack(obs) if obs else np.zeros((0, 0), np.float32),
        agent_action=np.asarray(cols[4], np.int64), b=np.asarray(cols[5], np.float32),
        action=np.asarray(cols[6], np.int64), intervene=np.asarray(cols[7], bool),
        wall_time=np.asarray(cols[8], np.float64), source=np.asarray(cols[9], str),
        latency_s=np.asarray(cols[10], np.float64))
