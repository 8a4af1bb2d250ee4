"""An actor's journal: a restarted outbox continues the numbering, resends what was not acknowledged (chunks
and episode summaries), and chunks the rows the dead one had formed; compaction and a torn tail change
none of that."""

from __future__ import annotations

import numpy as np
import pytest
from test_cores import OBS_DIM, rows

from actors import journal as journal_module
from actors.journal import JOURNAL_FORMAT, ActorProgress, Journal
from actors.outbox import Outbox
from protocol.codec import decode, encode
from protocol.messages import TRANSITION_COLUMNS, EpisodeSummary, TransitionChunk
from protocol.records import FormatError


def outbox(path, sent: list[bytes]) -> Outbox:
    return Outbox(0, OBS_DIM, 8, sent.append, resend_after_s=60.0, journal=Journal(path, OBS_DIM))


def run_steps(box: Outbox, transitions, start_step: int) -> None:
    for i, row in enumerate(transitions):
        step = start_step + i + 1
        box.add([row], ActorProgress(steps=step, episodes=step // 10, expert_steps=step // 3, handovers=step // 7,
                                     watched=step // 2, expert_budget_used=step // 3, episode_length=step % 10,
                                     aborted=0, person_steps=step // 4, person_handovers=step // 9))


def assert_rows_equal(got, want) -> None:
    assert len(got) == len(want)
    for a, b in zip(got, want):
        for name, spec in TRANSITION_COLUMNS.items():
            np.testing.assert_array_equal(np.asarray(getattr(a, name), spec.dtype), np.asarray(getattr(b, name), spec.dtype),
                                          err_msg=name)


@pytest.mark.parametrize("compact_bytes", [16 << 20, 600])
def test_a_restarted_outbox_continues_where_the_dead_one_stopped(tmp_path, monkeypatch, compact_bytes):
    monkeypatch.setattr(journal_module, "COMPACT_BYTES", compact_bytes)
    path, sent = tmp_path / "actor-0.journal", []
    data = rows(45, seed=3)
    first = outbox(path, sent)
    assert first.restore() is None
    run_steps(first, data[:20], 0)
    first.ack(1)
    run_steps(first, data[20:45], 20)        # dies here: chunks 0-4 sent (0 acked), 5 rows formed, not chunked
    assert first.next_seq == 5 and len(first.rows) == 5

    again_sent: list[bytes] = []
    second = outbox(path, again_sent)
    progress = second.restore()
    assert progress == ActorProgress(45, 4, 15, 6, 22, 15, 5, 0, 11, 5)
    assert second.next_seq == 5 and second.transitions_sent == 40
    assert sorted(second.unacked) == [1, 2, 3, 4]
    assert [second.unacked[s][1] for s in (1, 2, 3, 4)] == sent[1:5]
    assert_rows_equal(second.rows, data[40:45])
    second.resend_due()
    assert again_sent == sent[1:5] and second.resent_chunks == 4
    second.flush()
    last = decode(again_sent[-1], TransitionChunk)
    assert last.seq == 5 and len(last) == 5
    np.testing.assert_array_equal(last.obs, np.stack([r.obs for r in data[40:45]]))


def test_a_torn_journal_tail_is_dropped(tmp_path):
    path, sent = tmp_path / "actor-0.journal", []
    first = outbox(path, sent)
    run_steps(first, rows(12, seed=5), 0)
    first.journal.close()
    with path.open("ab") as fh:
        fh.write(b"\x40\x00\x00\x00garbage")
    second = outbox(path, [])
    assert second.restore().steps == 12 and second.next_seq == 1
    run_steps(second, rows(4, seed=6), 12)
    second.journal.close()
    assert Journal(path, OBS_DIM).restored.progress.steps == 16


def test_a_journal_from_before_format_versions_is_refused_by_name_and_kept(tmp_path):
    """Its STATE records had two counters fewer: refused by its format, not a bare struct.error."""
    path = tmp_path / "actor-0.journal"
    first = outbox(path, [])
    run_steps(first, rows(3, seed=5), 0)
    first.journal.close()
    old = path.read_bytes()[len(JOURNAL_FORMAT.frame()):]
    path.write_bytes(old)
    with pytest.raises(FormatError, match=f"{path}: field 'format' missing .*expected format '{JOURNAL_FORMAT.name}'"):
        Journal(path, OBS_DIM)
    assert path.read_bytes() == old


def summary(seq: int) -> EpisodeSummary:
    return EpisodeSummary(actor_id=0, seq=seq, episode=seq + 1, ret=-1.5 * seq, length=10, expert_steps=2, handovers=1, watched=2,
                          gaps=np.zeros(0, np.int32),
                          person_gaps=np.zeros(0, np.int32), outcome="timeout", env_steps=10 * (seq + 1), policy_version=3)


@pytest.mark.parametrize("compact_bytes", [16 << 20, 600])
def test_episode_summaries_are_kept_until_acknowledged_and_resent_by_a_restarted_actor(tmp_path, monkeypatch,
                                                                                       compact_bytes):
    monkeypatch.setattr(journal_module, "COMPACT_BYTES", compact_bytes)
    path, chunks, summaries = tmp_path / "actor-0.journal", [], []
    first = Outbox(0, OBS_DIM, 8, chunks.append, 60.0, Journal(path, OBS_DIM), summaries.append)
    assert first.restore() is None
    run_steps(first, rows(20, seed=4), 0)
    for seq in range(4):
        first.add_summary(summary(seq))
    assert [encode(decode(p, EpisodeSummary)) for p in summaries] == [encode(summary(s)) for s in range(4)]
    first.ack(1, 2)
    assert sorted(first.summaries.pending) == [2, 3] and sorted(first.unacked) == [1]
    first.resend_due()
    assert len(summaries) == 4
    run_steps(first, rows(30, seed=5), 20)        # dies here: summaries 2 and 3 not acknowledged

    again: list[bytes] = []
    second = Outbox(0, OBS_DIM, 8, [].append, 60.0, Journal(path, OBS_DIM), again.append)
    second.restore()
    second.resend_due()
    assert again == summaries[2:4]
    second.ack(second.next_seq, 4)
    assert second.summaries.pending == {}
    second.journal.close()
    assert Journal(path, OBS_DIM).restored.summaries == {}
