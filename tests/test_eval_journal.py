"""The evaluator's journal (``actors.eval_journal``): seeds blocks, evaluations played, the best weights and
the candidate in flight, read back by a successor."""

from __future__ import annotations

import msgpack
import numpy as np

from actors.eval_journal import EvaluatorJournal
from protocol.messages import PolicyWeights


def weights(version: int) -> PolicyWeights:
    params = [np.full((8, 4), version, np.float32), np.zeros(4, np.float32)]
    return PolicyWeights(version=version, env_steps=100 * version, updates=version, dropout=0.1, params=params,
                         final=False)


def test_a_candidate_joins_the_best_once_acknowledged_and_a_successor_reads_everything_back(tmp_path):
    path = tmp_path / "evaluator.state"
    journal = EvaluatorJournal(path, 100)
    assert [journal.begin(), journal.begin()] == [0, 1]
    journal.played_one((1, 100, False), (180.0, weights(1)), None)
    journal.played_one((1, 10, False), None, None)
    assert journal.best_weights is None, "not before the learner acknowledges it"
    journal.acknowledged((7, 100, False), kept=True)
    assert journal.best_weights is None
    journal.acknowledged((1, 100, False), kept=True)
    assert journal.best_weights.version == 1 and journal.unconfirmed is None
    journal.played_one((2, 100, False), (180.0, weights(2)), None)
    journal.acknowledged((2, 100, False), kept=True)
    assert journal.best_weights.version == 1, "the first of equal ones stays"
    journal.played_one((3, 100, False), (190.0, weights(3)), None)

    again = EvaluatorJournal(path, 100)
    assert again.begin() == 2 and again.played == {(1, 100, False), (1, 10, False), (2, 100, False), (3, 100, False)}
    assert again.best is not None and again.best[0] == 180.0 and again.best_weights.version == 1
    np.testing.assert_array_equal(again.best_weights.params[0], weights(1).params[0])
    again.not_in_flight((3, 100, False))
    again.acknowledged((3, 100, False), kept=True)
    assert again.best_weights.version == 3
    assert EvaluatorJournal(path, 100).best_weights.version == 3


def test_a_candidate_that_never_left_does_not_count(tmp_path):
    path = tmp_path / "evaluator.state"
    journal = EvaluatorJournal(path, 100)
    journal.played_one((4, 100, False), (300.0, weights(4)), None)
    successor = EvaluatorJournal(path, 100)
    successor.not_in_flight(None)
    successor.acknowledged((4, 100, False), kept=True)
    assert successor.best_weights is None and EvaluatorJournal(path, 100).unconfirmed is None


def test_a_candidate_whose_weights_the_learner_did_not_keep_never_joins_the_best(tmp_path):
    journal = EvaluatorJournal(tmp_path / "evaluator.state", 100)
    journal.played_one((1, 100, False), (100.0, weights(1)), None)
    journal.acknowledged((1, 100, False), kept=True)
    journal.played_one((2, 100, False), (300.0, weights(2)), None)
    journal.acknowledged((2, 100, False), kept=False)
    assert journal.best_weights.version == 1 and journal.unconfirmed is None
    assert EvaluatorJournal(tmp_path / "evaluator.state", 100).best_weights.version == 1


def test_what_is_due_next_is_read_back_and_a_state_written_before_it_was_kept_starts_at_the_first(tmp_path):
    path = tmp_path / "evaluator.state"
    journal = EvaluatorJournal(path, 100)
    assert (journal.next_at, journal.full_due) == (100, None)
    journal.played_one((6, 10, False), None, (700, weights(6)))
    successor = EvaluatorJournal(path, 100)
    assert successor.next_at == 700 and successor.full_due.version == 6 and (6, 10, False) in successor.played
    np.testing.assert_array_equal(successor.full_due.params[0], weights(6).params[0])
    state = msgpack.unpackb(path.read_bytes())
    path.write_bytes(msgpack.packb({k: v for k, v in state.items() if k not in ("next_at", "full_due")}))
    older = EvaluatorJournal(path, 100)
    assert (older.next_at, older.full_due, older.begun) == (100, None, 0)


def test_a_file_that_is_not_the_state_is_removed_with_an_error(tmp_path, caplog):
    for content in (b"\x00garbage", msgpack.packb({"begun": 1}), msgpack.packb(
            {"begun": 1, "played": [], "best": [1.0, b"not a message"], "unconfirmed": None})):
        path = tmp_path / "evaluator.state"
        path.write_bytes(content)
        with caplog.at_level("ERROR"):
            journal = EvaluatorJournal(path, 100)
        assert journal.begun == 0 and journal.best is None and not path.exists()
        assert "is not the evaluator's state" in caplog.text
        caplog.clear()


def test_without_a_path_nothing_is_written(tmp_path):
    journal = EvaluatorJournal(None, 100)
    journal.played_one((1, 100, False), (5.0, weights(1)), None)
    journal.acknowledged((1, 100, False), kept=True)
    assert journal.best_weights.version == 1 and list(tmp_path.iterdir()) == []
