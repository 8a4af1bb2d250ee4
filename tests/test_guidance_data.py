"""Guidance datasets: the expert rows of stored chunks written with every column, read back exactly, and
preloaded into a learner's replay as expert rows that are not env steps."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from actors.journal import Journal
from learner.core import LearnerCore
from learner.guidance_data import GUIDANCE, GUIDANCE_FORMAT, GuidanceWriter, expert_rows, read_guidance
from protocol.codec import ProtocolError, encode
from protocol.config import load_config
from protocol.messages import SOURCES, TRANSITION_COLUMNS, Transition, chunk_of
from protocol.records import FormatError, frame

OBS_DIM, N_ACTIONS = 8, 4


def chunk(seq: int, sources: list[str], actor_id: int = 0):
    rng = np.random.default_rng(seq)
    rows = [Transition(obs=rng.normal(size=OBS_DIM).astype(np.float32), action=int(rng.integers(N_ACTIONS)),
                       reward=float(rng.normal()), next_obs=rng.normal(size=OBS_DIM).astype(np.float32),
                       terminated=bool(rng.random() < 0.3), truncated=False, discount=float(rng.uniform(0.9, 1)),
                       b=float(rng.lognormal()), source=SOURCES.index(s), agent_action=int(rng.integers(N_ACTIONS)),
                       policy_version=seq, episode=seq) for s in sources]
    return chunk_of(actor_id, seq, rows, OBS_DIM)


def test_only_expert_rows_are_written_and_read_back_with_every_column(tmp_path):
    chunks = [chunk(0, ["agent", "human", "agent", "heuristic"]), chunk(1, ["agent"] * 3),
              chunk(2, ["noisy", "human"], actor_id=3)]
    writer = GuidanceWriter(tmp_path / "g.msgpack")
    for c in chunks:
        writer.add(c)
    assert writer.rows == 0
    writer.write_durable()
    assert writer.rows == 4
    writer.close()
    assert writer.rows == 4
    back = read_guidance([tmp_path / "g.msgpack"])
    assert [len(c) for c in back] == [2, 2] and [c.actor_id for c in back] == [0, 3]
    for original, read in zip((chunks[0], chunks[2]), back):
        keep = original.source != SOURCES.index("agent")
        for name in TRANSITION_COLUMNS:
            np.testing.assert_array_equal(getattr(read, name), getattr(original, name)[keep])
    assert expert_rows(chunks[1]) is None


def test_a_truncated_dataset_keeps_its_whole_chunks_and_garbage_is_refused(tmp_path, caplog):
    path = tmp_path / "g.msgpack"
    writer = GuidanceWriter(path)
    writer.add(chunk(0, ["human"] * 5))
    writer.add(chunk(1, ["human"] * 5))
    writer.close()
    path.write_bytes(path.read_bytes()[:-7])
    with caplog.at_level(logging.WARNING):
        assert [len(c) for c in read_guidance([path])] == [5]
    assert "torn record" in caplog.text
    again = GuidanceWriter(path)
    again.add(chunk(2, ["noisy"] * 3))
    again.close()
    assert [len(c) for c in read_guidance([path])] == [5, 3]
    (tmp_path / "bad.msgpack").write_bytes(b"\xc4\x03abc")
    with pytest.raises(ProtocolError):
        read_guidance([tmp_path / "bad.msgpack"])


def test_a_dataset_of_another_format_is_refused_by_name(tmp_path):
    """An actor's journal given as a dataset, or a dataset written before record files had a format."""
    journal = tmp_path / "actor-0.journal"
    Journal(journal, OBS_DIM).close()
    with pytest.raises(FormatError, match=f"{journal}: field 'format' is 'udwer actor journal', expected "
                                          f"'{GUIDANCE_FORMAT.name}'"):
        read_guidance([journal])
    old = tmp_path / "old.msgpack"
    old.write_bytes(frame(GUIDANCE, encode(chunk(0, ["human"] * 5))))
    with pytest.raises(FormatError, match=f"{old}: field 'format' missing"):
        read_guidance([old])


def test_preloaded_rows_are_expert_rows_of_the_replay_but_not_env_steps():
    cfg = load_config(overrides=["network.hidden=[16]", "learner.buffer_size=256", "learner.batch_size=16",
                                 "learner.learning_starts=32", "transport.chunk_size=16"])
    core = LearnerCore(cfg, OBS_DIM, N_ACTIONS)
    core.preload(expert_rows(chunk(0, ["human"] * 10 + ["heuristic"] * 2)))
    assert (core.preloaded_expert_rows, core.replay.size, core.replay.inserted) == (12, 12, 0)
    assert core.replay.expert_fraction == 1.0 and core.steps_by_source == {} and core.updates_due() == 0
    core.ingest(chunk(1, ["agent"] * 36))
    assert core.replay.inserted == 36 and core.replay.size == 48
    with pytest.raises(ValueError, match="rows of the agent"):
        core.preload(chunk(2, ["agent", "human"]))
    with pytest.raises(ValueError, match="observations of width 8, env has 6"):
        LearnerCore(cfg, 6, N_ACTIONS).preload(expert_rows(chunk(3, ["human"])))
    assert LearnerCore(cfg, OBS_DIM, N_ACTIONS).state_dict()["preloaded_expert_rows"] == 0
