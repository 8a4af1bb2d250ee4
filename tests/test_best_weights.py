"""The evaluator's best weights (``actors.best_weights``): the highest full evaluation, kept on disk."""

from __future__ import annotations

import msgpack
import numpy as np

from actors.best_weights import BestWeights
from protocol.messages import PolicyWeights


def weights(version: int) -> PolicyWeights:
    params = [np.full((8, 4), version, np.float32), np.zeros(4, np.float32)]
    return PolicyWeights(version=version, env_steps=100 * version, updates=version, dropout=0.1, params=params,
                         final=False)


def test_the_highest_is_kept_the_first_of_equal_ones_and_a_successor_reads_it_back(tmp_path):
    path = tmp_path / "evaluator.best"
    best = BestWeights(path)
    assert best.weights is None
    assert best.offer(weights(1), 100.0) and best.offer(weights(2), 180.0)
    assert not best.offer(weights(3), 180.0) and not best.offer(weights(4), 90.0)
    assert best.weights is not None and best.weights.version == 2
    again = BestWeights(path)
    assert again.mean_return == 180.0 and again.weights is not None and again.weights.version == 2
    np.testing.assert_array_equal(again.weights.params[0], weights(2).params[0])
    assert not again.offer(weights(5), 170.0) and again.offer(weights(6), 181.0)
    assert BestWeights(path).weights.version == 6


def test_a_file_that_does_not_hold_them_is_removed_with_an_error(tmp_path, caplog):
    for content in (b"\x00garbage", msgpack.packb([1.0, b"not a message"]), msgpack.packb(["high", b""])):
        path = tmp_path / "evaluator.best"
        path.write_bytes(content)
        with caplog.at_level("ERROR"):
            best = BestWeights(path)
        assert best.weights is None and best.mean_return is None and not path.exists()
        assert "does not hold the best weights" in caplog.text
        caplog.clear()


def test_without_a_path_nothing_is_written(tmp_path):
    best = BestWeights(None)
    assert best.offer(weights(1), 5.0) and best.weights.version == 1
    assert list(tmp_path.iterdir()) == []
