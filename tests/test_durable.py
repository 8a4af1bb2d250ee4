"""The learner's durable state without a bus: checkpoint format, the chunk log, recovery after a crash."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch
from old_files import unversioned_checkpoint
from test_cores import chunk, counters, learner

from deploy.simulate import MemoryRun
from learner import durable
from learner.accounting import EpisodeLedgers
from learner.durable import (
    FOOTER,
    LOG_FORMAT,
    CheckpointError,
    DurableStore,
    learner_state,
    read_checkpoint,
    rebuild,
    write_checkpoint,
)
from protocol.codec import OLDEST_PROTOCOL, PROTOCOL_VERSION, encode
from protocol.config import load_config
from protocol.records import FileFormat, FormatError, RecordWriter, frame, read_records

FMT = FileFormat("test log", 1)


def replay_columns(core) -> dict[str, np.ndarray]:
    return {name: column[: core.replay.size].copy() for name, column in core.replay.columns.items()}


def acknowledged(core) -> dict:
    """Per actor: chunks stored contiguously, rows stored, chunks received beyond (dropped resends aside)."""
    return {i: (ledger.contiguous, ledger.stored, sorted(ledger.received)) for i, ledger in core.ledgers.items()}


def assert_same_replay(a, b) -> None:
    assert counters(a)["replay"] == counters(b)["replay"] and acknowledged(a) == acknowledged(b)
    for name, column in replay_columns(a).items():
        np.testing.assert_array_equal(column, replay_columns(b)[name], err_msg=name)


@pytest.mark.parametrize("algo", ["udwer", "phil"])
def test_a_checkpoint_holds_tensors_and_plain_data_only(tmp_path, algo):
    core = learner(algo)
    for seq in range(3):
        core.ingest(chunk(seq))
    core.train(10)
    path = tmp_path / "state.ckpt"
    size = write_checkpoint(path, learner_state(core, 7))
    data = path.read_bytes()
    assert size == len(data)
    payload = torch.load(io.BytesIO(data[: -FOOTER.size]), weights_only=True)
    assert payload["redone_updates"] == 7
    replay = payload["core"]["replay"]
    assert isinstance(replay["columns"]["obs"]["__numpy__"], torch.Tensor)
    restored = learner(algo)
    restored.load_state_dict(read_checkpoint(path)["core"])
    assert counters(restored) == counters(core)
    assert_same_replay(restored, core)
    assert not list(tmp_path.glob("*.tmp"))


def test_a_learner_with_layer_norm_restores_its_networks_and_trains_on_as_before(tmp_path):
    algo = "udwer"
    core = learner(algo, "network.layer_norm=true")
    for seq in range(3):
        core.ingest(chunk(seq))
    core.train(10)
    path = tmp_path / "state.ckpt"
    write_checkpoint(path, learner_state(core, 0))
    restored = learner(algo, "network.layer_norm=true")
    restored.load_state_dict(read_checkpoint(path)["core"])
    sent, back = core.weights(), restored.weights()
    assert back.layer_norm and len(back.params) == 2 + 4 * len(core.cfg.network.hidden)
    for got, want in zip(back.params, sent.params, strict=True):
        np.testing.assert_array_equal(got, want)
    core.train(5)
    restored.train(5)
    for got, want in zip(restored.weights().params, core.weights().params, strict=True):
        np.testing.assert_array_equal(got, want)
    assert not np.array_equal(core.weights().params[2], sent.params[2])
    with pytest.raises(RuntimeError, match="LayerNorm|body"):
        learner(algo).load_state_dict(read_checkpoint(path)["core"])


@pytest.mark.parametrize("damage,message", [(lambda d: d[: len(d) // 2], "no udwer checkpoint footer"),
                                            (lambda d: d[:100] + bytes([d[100] ^ 1]) + d[101:], "checksum mismatch"),
                                            (lambda d: d[:10], "truncated")])
def test_a_damaged_checkpoint_is_named_with_what_is_wrong(tmp_path, damage, message):
    path = tmp_path / "state.ckpt"
    write_checkpoint(path, learner_state(learner(), 0))
    path.write_bytes(damage(path.read_bytes()))
    with pytest.raises(CheckpointError, match=message) as err:
        read_checkpoint(path)
    assert str(path) in str(err.value)


def test_a_torn_last_record_is_dropped_and_cut_before_appending(tmp_path):
    path = tmp_path / "log"
    writer = RecordWriter(path, FMT, "flush")
    for i in range(3):
        writer.append(1, bytes([i]) * 100)
    writer.close()
    whole = path.read_bytes()
    path.write_bytes(whole + frame(1, b"x" * 50)[:30])
    contents = read_records(path, FMT)
    assert [r.payload[0] for r in contents.records] == [0, 1, 2]
    assert "torn record" in contents.problem and contents.good_bytes == len(whole)
    writer = RecordWriter(path, FMT, "flush")
    writer.append(2, b"after")
    writer.close()
    contents = read_records(path, FMT)
    assert contents.problem is None
    assert [r.kind for r in contents.records] == [1, 1, 1, 2] and contents.records[-1].payload == b"after"


def test_a_corrupt_record_stops_the_log_there(tmp_path):
    path = tmp_path / "log"
    path.write_bytes(FMT.frame() + frame(1, b"a" * 10) + frame(1, b"b" * 10)[:-1] + b"B" + frame(1, b"c" * 10))
    contents = read_records(path, FMT)
    assert [r.payload for r in contents.records] == [b"a" * 10]
    assert "checksum mismatch" in contents.problem


@pytest.mark.parametrize("first,message", [
    (b"", r"field 'format' missing \(written by an older udwer.*expected format 'test log'"),
    (FileFormat("another log", 1).frame(), r"field 'format' is 'another log', expected 'test log'"),
    (FileFormat("test log", 2).frame(), r"field 'version' is 2, expected 1"),
    (frame(0, json.dumps({"format": "test log", "version": 1, "protocol": OLDEST_PROTOCOL - 1}).encode()),
     f"field 'protocol' is {OLDEST_PROTOCOL - 1}, expected '{OLDEST_PROTOCOL}-{PROTOCOL_VERSION}'"),
], ids=["before-formats", "another-kind", "another-version", "another-wire-protocol"])
def test_a_record_file_of_another_format_is_refused_by_name_and_left_as_it_is(tmp_path, first, message):
    path = tmp_path / "log"
    path.write_bytes(first + frame(1, b"a" * 10))
    before = path.read_bytes()
    for read in (lambda: read_records(path, FMT), lambda: RecordWriter(path, FMT, "flush")):
        with pytest.raises(FormatError, match=message) as err:
            read()
        assert str(err.value).startswith(f"{path}: ")
    assert path.read_bytes() == before


def test_a_new_record_file_begins_with_its_format_and_an_empty_one_gets_it(tmp_path):
    path = tmp_path / "log"
    RecordWriter(path, FMT, "flush").close()
    assert path.read_bytes() == FMT.frame() and read_records(path, FMT).records == []
    path.write_bytes(FMT.frame()[:5])
    writer = RecordWriter(path, FMT, "flush")
    writer.append(1, b"x")
    writer.close()
    assert read_records(path, FMT).records == [(1, b"x")]


def test_a_checkpoint_from_before_format_versions_is_refused_naming_the_field_not_a_bare_key_error(tmp_path):
    """The old replay had no count of the expert's rows lost: refused by its format, not a KeyError deep in
    the replay's load; a weights file from then still plays (``unversioned``)."""
    state = learner_state(learner(), 0)
    del state["core"]["replay"]["expert_rows_lost"]
    path = tmp_path / "checkpoints" / "state-000001.ckpt"
    path.parent.mkdir()
    unversioned_checkpoint(path, state)
    expected = rf"field 'format_version' missing .* expected format_version {durable.CHECKPOINT_FORMAT}"
    with pytest.raises(FormatError, match=expected) as err:
        read_checkpoint(path)
    assert str(err.value).startswith(f"{path}: ")
    with pytest.raises(FormatError, match="format_version"):
        DurableStore(path.parent).recover()
    assert path.exists(), "refused, not set aside as damaged (the previous checkpoint is no older format's fix)"
    assert read_checkpoint(path, unversioned=True)["redone_updates"] == 0


def test_a_checkpoint_of_another_format_version_is_refused(tmp_path, monkeypatch):
    path = tmp_path / "state.ckpt"
    monkeypatch.setattr(durable, "CHECKPOINT_FORMAT", 7)
    write_checkpoint(path, learner_state(learner(), 0))
    monkeypatch.undo()
    for unversioned in (False, True):
        with pytest.raises(FormatError, match=f"{path}: field 'format_version' is 7, expected {durable.CHECKPOINT_FORMAT}"):
            read_checkpoint(path, unversioned)


def test_a_chunk_log_from_before_format_versions_is_refused(tmp_path):
    path = tmp_path / "chunks-000000.log"
    path.write_bytes(frame(1, encode(chunk(0))))
    with pytest.raises(FormatError, match=f"{path}: field 'format' missing.*expected format '{LOG_FORMAT.name}'"):
        DurableStore(tmp_path).recover()


def feed(core, store, seqs) -> None:
    """What the learner's shell does: ingest, log what was new, sync before acknowledging."""
    for seq in seqs:
        c = chunk(seq)
        if core.ingest(c):
            store.log_chunk(encode(c))
    store.sync()


def test_recovery_rebuilds_exactly_the_acknowledged_replay(tmp_path):
    store = DurableStore(tmp_path, "fsync")
    assert store.recover().state is None
    original = learner()
    feed(original, store, range(3))
    original.train(40)
    at_checkpoint = original.ddqn.updates
    store.log_progress(original.ddqn.updates, original.version)
    store.checkpoint(learner_state(original, 0))
    feed(original, store, [4, 3, 5, 3])
    original.train(30)
    store.log_progress(original.ddqn.updates, original.version)
    store.log_chunk(encode(chunk(99)))      # ingested but never synced, so never acknowledged: lost with the crash

    again = DurableStore(tmp_path, "fsync")
    recovery = again.recover()
    assert recovery.problems == [] and len(recovery.chunks) == 3
    restored = learner()
    redo, redone = rebuild(restored, recovery)
    assert restored.ddqn.updates == at_checkpoint and redo == redone == original.ddqn.updates - at_checkpoint > 0
    assert_same_replay(restored, original)
    assert restored.version > original.version
    assert restored.credits([0], {})[0].acked_seq == original.credits([0], {})[0].acked_seq == 6


def test_a_corrupt_newest_checkpoint_falls_back_to_the_previous_with_the_same_replay(tmp_path):
    store = DurableStore(tmp_path, "flush")
    store.recover()
    original = learner()
    for part in ([0, 1], [2, 3], [4, 5]):
        feed(original, store, part)
        original.train(20)
        store.log_progress(original.ddqn.updates, original.version)
        store.checkpoint(learner_state(original, 0), background=True)
    feed(original, store, [6])
    store.wait()
    assert sorted(p.name for p in tmp_path.glob("state-*")) == ["state-000002.ckpt", "state-000003.ckpt"]
    newest = tmp_path / "state-000003.ckpt"
    newest.write_bytes(newest.read_bytes()[:-5])

    recovery = DurableStore(tmp_path, "flush").recover()
    assert len(recovery.problems) == 1 and "state-000003.ckpt" in recovery.problems[0]
    assert "falling back" in recovery.problems[0]
    restored = learner()
    redo, _ = rebuild(restored, recovery)
    assert_same_replay(restored, original)
    assert redo == original.ddqn.updates - restored.ddqn.updates > 0


def test_updates_redone_by_earlier_recoveries_are_counted_once_each(tmp_path):
    store = DurableStore(tmp_path, "flush")
    store.recover()
    core = learner()
    feed(core, store, range(4))
    core.train(10)
    store.checkpoint(learner_state(core, 0))
    core.train(15)
    store.log_progress(core.ddqn.updates, core.version)       # crash at 25 updates, checkpoint at 10

    first = DurableStore(tmp_path, "flush")
    second_core = learner()
    redo, total = rebuild(second_core, first.recover())
    assert (redo, total) == (15, 15)
    first.log_redone(redo)
    second_core.train(20)
    first.log_progress(second_core.ddqn.updates, second_core.version)   # crash again at 30 updates

    redo, total = rebuild(learner(), DurableStore(tmp_path, "flush").recover())
    assert (redo, total) == (20, 35)


def test_episode_summaries_are_logged_once_and_acknowledged_contiguously_across_a_restart():
    ledgers = EpisodeLedgers([0, 1])
    assert [ledgers.accept(0, seq) for seq in (0, 2, 1, 2, 0)] == [True, True, True, False, False]
    assert ledgers.accept(1, 1) and ledgers.acked() == {0: 3, 1: 0} and ledgers.duplicates == 2
    with pytest.raises(ValueError, match="unknown actor 7"):
        ledgers.accept(7, 0)
    logged = [{"actor_id": 0, "seq": s} for s in (0, 1, 2)] + [{"actor_id": 1, "seq": 1}]
    restarted = EpisodeLedgers([0, 1], logged)
    assert restarted.acked() == {0: 3, 1: 0}
    assert not restarted.accept(0, 1) and restarted.accept(1, 0) and not restarted.accept(1, 1)
    assert restarted.acked() == {0: 3, 1: 2}


def disk_full(path, state):
    raise OSError(28, "No space left on device")


def test_a_checkpoint_writer_that_dies_fails_the_learner(tmp_path, monkeypatch):
    deaths = []
    store = DurableStore(tmp_path, "flush", on_death=deaths.append)
    store.recover()

    monkeypatch.setattr(durable, "write_checkpoint", disk_full)
    store.checkpoint(learner_state(learner(), 0), background=True)
    store.wait()
    assert deaths == ["thread checkpoint-writer died: OSError: [Errno 28] No space left on device"]


def test_on_the_memory_bus_a_dead_checkpoint_writer_fails_the_run_not_the_process(tmp_path, monkeypatch):
    """The whole simulated job is one process (in a study, one worker): the writer's death fails that run,
    named and counted, where the Zenoh learner's process would exit 70 (here it would end pytest)."""
    monkeypatch.setattr(durable, "write_checkpoint", disk_full)
    cfg = load_config(None, ["network.hidden=[32, 32]", "run.steps=1500", "learner.learning_starts=300",
                             "learner.checkpoint_every=100", "run.stop_when_solved=false", "eval.episodes=3",
                             "eval.screen_episodes=0"])
    summary = MemoryRun(cfg, "full-disk", tmp_path / "run").run()
    assert summary["status"] == "failed" and summary["thread_deaths"] == 1
    assert summary["failure"].startswith("learner-0 failed at ")
    assert summary["failure"].endswith("thread checkpoint-writer died: OSError: [Errno 28] No space left on device")
