"""Run directories as an interrupted run leaves them, with one file written as udwer wrote it before its
files carried a format: what ``udwer run --resume`` and the roles must refuse by name."""

from __future__ import annotations

import hashlib
import io
import time
from pathlib import Path

import torch

from actors.journal import JOURNAL_FORMAT, ActorProgress, Delivery, Journal, journal_path
from deploy.supervise import part_record, write_launch
from learner.core import LearnerCore
from learner.durable import FOOTER, LOG_FORMAT, MAGIC, DurableStore, learner_state, read_checkpoint, to_storable
from learner.files import CHECKPOINTS, GUIDANCE_FILE
from learner.guidance_data import GUIDANCE, GUIDANCE_FORMAT
from protocol.config import load_config, save_config
from protocol.records import FileFormat, RecordWriter

OLD = ("checkpoint", "chunk log", "journal", "guidance dataset")
"""Which file of :func:`run_dir_with_an_old` predates the formats."""
RUN = ["network.hidden=[8]", "learner.buffer_size=256", "run.actors=2"]


def unversioned_checkpoint(path: Path, state: dict) -> None:
    """``state`` written as udwer wrote checkpoints before they carried a format version."""
    buffer = io.BytesIO()
    torch.save(to_storable(state), buffer)
    payload = buffer.getvalue()
    path.write_bytes(payload + FOOTER.pack(MAGIC, len(payload), hashlib.sha256(payload).digest()))


def strip_format(path: Path, fmt: FileFormat) -> None:
    """``path`` as udwer wrote record files before they began with a format record."""
    path.write_bytes(path.read_bytes()[len(fmt.frame()):])


def run_dir_with_an_old(old: str | None, run_dir: Path) -> Path | None:
    """An interrupted run's directory (config, launch.json, logs/, a checkpoint and the log after it, both actors'
    journals, the guidance dataset), every file of the current format but the ``old`` one (an ``OLD`` name;
    None: none); returns that file's path."""
    cfg = load_config(None, RUN)
    (run_dir / "logs").mkdir(parents=True)
    save_config(cfg, run_dir / "config.json")
    write_launch(run_dir, "old", [part_record(time.time(), "interrupted", [])])
    store = DurableStore(run_dir / CHECKPOINTS)
    store.recover()
    store.checkpoint(learner_state(LearnerCore(cfg, 8, 4), 0))
    store.log_progress(0, 1)
    store.close()
    for actor_id in range(cfg.logical_actors):
        journal = Journal(journal_path(run_dir / "journal", actor_id), 8)
        journal.step(ActorProgress(*[0] * len(ActorProgress._fields)), Delivery(0, 0, 0))
        journal.close()
    guidance = RecordWriter(run_dir / GUIDANCE_FILE, GUIDANCE_FORMAT, "flush")
    guidance.append(GUIDANCE, b"rows")
    guidance.close()
    paths = {"checkpoint": run_dir / CHECKPOINTS / "state-000001.ckpt",
             "chunk log": run_dir / CHECKPOINTS / "chunks-000001.log",
             "journal": journal_path(run_dir / "journal", 1), "guidance dataset": run_dir / GUIDANCE_FILE}
    if old == "checkpoint":
        unversioned_checkpoint(paths[old], read_checkpoint(paths[old]))
    elif old is not None:
        strip_format(paths[old], {"chunk log": LOG_FORMAT, "journal": JOURNAL_FORMAT,
                                  "guidance dataset": GUIDANCE_FORMAT}[old])
    return None if old is None else paths[old]
