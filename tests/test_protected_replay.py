"""The expert's rows survive the replay ring (``learner.protected_expert_share``): the ring writes over the
agent's rows only, the weightings' sums and the samplers' sets stay exact, a checkpoint brings it all back."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from test_math import OBS_DIM, make_chunk

from learner.durable import read_checkpoint, write_checkpoint
from learner.replay import ReplayBuffer
from learner.sampling import ExpertOnlySampler, ExpertShareSampler, PrioritizedSampler
from learner.weighting import Eq5Weighting, UdwerWeighting
from protocol.config import ConfigError, load_config

CAPACITY = 400


def chunks(rng: np.random.Generator, rows: int, expert_p: float, start_seq: int = 0, size: int = 16):
    """Chunks of ``rows`` rows in all, each row the expert's with probability ``expert_p``."""
    for k, begin in enumerate(range(0, rows, size)):
        n = min(size, rows - begin)
        yield make_chunk(rng.lognormal(-1.0, 1.5, n).astype(np.float32), rng.random(n) < expert_p,
                         seq=start_seq + k, rng=rng)


def expert_then_machine(buf: ReplayBuffer, rng: np.random.Generator, expert_rows: int, machine_rows: int,
                        check=None) -> np.ndarray:
    """The expert's rows first (as in a run: the agent asks most while it knows least), then only the
    agent's, past the capacity several times; returns the expert rows' observations."""
    demo = make_chunk(rng.lognormal(-1.0, 1.5, expert_rows).astype(np.float32), np.ones(expert_rows, bool), rng=rng)
    buf.add(demo, preloaded=True)
    for chunk in chunks(rng, machine_rows, 0.0, start_seq=1):
        buf.add(chunk)
        if check is not None:
            check(buf)
    return demo.obs


def held_expert_obs(buf: ReplayBuffer) -> np.ndarray:
    held = buf.expert[: buf.size]
    return buf.columns["obs"][: buf.size][held]


def same_rows(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and np.array_equal(a[np.lexsort(a.T)], b[np.lexsort(b.T)])


def test_the_experts_rows_survive_the_ring_filled_past_capacity_and_are_drawn_at_the_share(caplog):
    caplog.set_level(logging.INFO, logger="learner.replay")
    share = 0.3
    buf = ReplayBuffer(CAPACITY, OBS_DIM, UdwerWeighting(0.5, 2.0, share), ExpertShareSampler(CAPACITY, share),
                       protected_expert_rows=CAPACITY // 2)
    demo = expert_then_machine(buf, np.random.default_rng(0), 60, 6 * CAPACITY)
    assert buf.size == CAPACITY and buf.inserted == 6 * CAPACITY
    assert buf.expert_rows == 60 and buf.expert_rows_lost == 0
    assert same_rows(held_expert_obs(buf), demo)
    assert [r.getMessage() for r in caplog.records] == [
        "replay: the ring is full; it passes over the expert's 60 rows and writes over the agent's (protected up to "
        "200 expert rows)"]
    rng = np.random.default_rng(1)
    drawn = np.concatenate([batch.index for batch in buf.sample_many(64, 400, rng)])
    assert np.mean(buf.expert[drawn]) == pytest.approx(share, abs=0.01)
    expert_draws = np.bincount(drawn[buf.expert[drawn]], minlength=CAPACITY)[buf.expert]
    assert expert_draws.min() > 0.5 * expert_draws.mean()

    plain = ReplayBuffer(CAPACITY, OBS_DIM, UdwerWeighting(0.5, 2.0, share), ExpertShareSampler(CAPACITY, share))
    expert_then_machine(plain, np.random.default_rng(0), 60, 6 * CAPACITY)
    assert plain.expert_rows == 0 and plain.expert_rows_lost == 60
    assert not plain.expert.any()


def test_the_imitation_sampler_still_draws_only_the_experts_rows_after_the_ring_wrapped():
    buf = ReplayBuffer(CAPACITY, OBS_DIM, UdwerWeighting(0.5, 2.0, 0.3), ExpertOnlySampler(CAPACITY),
                       protected_expert_rows=CAPACITY // 2)
    demo = expert_then_machine(buf, np.random.default_rng(2), 40, 3 * CAPACITY)
    batch = buf.sample(512, np.random.default_rng(3))
    assert batch.expert.all() and len(np.unique(batch.index)) == 40
    assert same_rows(np.unique(batch.obs, axis=0), demo)


def recomputed_sums(buf: ReplayBuffer) -> dict[str, float]:
    b = np.maximum(buf.columns["b"][: buf.size].astype(np.float64), 1e-8)
    machine = ~buf.expert[: buf.size]
    return {"n_h": int((~machine).sum()), "n_m": int(machine.sum()), "inv": float(np.sum(1.0 / b[machine])),
            "log": float(np.sum(np.log(b[machine])))}


@pytest.mark.parametrize("weighting,sum_of", [(Eq5Weighting(), "inv"), (UdwerWeighting(0.5, 2.0, 0.3), "log")])
def test_the_weighting_sums_and_the_samplers_sets_equal_a_recomputation_after_every_write(weighting, sum_of):
    sampler = ExpertShareSampler(CAPACITY, 0.3)

    def check(buf: ReplayBuffer) -> None:
        want = recomputed_sums(buf)
        assert (weighting.n_h, weighting.n_m) == (want["n_h"], want["n_m"]) == (buf.expert_rows, buf.size - buf.expert_rows)
        assert weighting.machine_sum == pytest.approx(want[sum_of], rel=1e-9, abs=1e-9)
        assert sorted(sampler.members[: sampler.n_h]) == list(np.flatnonzero(buf.expert[: buf.size]))
        assert np.count_nonzero(sampler.slot >= 0) == sampler.n_h

    buf = ReplayBuffer(CAPACITY, OBS_DIM, weighting, sampler, protected_expert_rows=120)
    rng = np.random.default_rng(4)
    expert_then_machine(buf, rng, 50, 2 * CAPACITY, check)
    for chunk in chunks(rng, 8 * CAPACITY, 0.15, start_seq=100):
        buf.add(chunk)
        check(buf)
    assert buf.expert_rows_lost > 0 and 120 - 16 <= buf.expert_rows <= 120 + 16


def test_past_the_bound_the_ring_writes_over_the_experts_rows_too(caplog):
    """An expert that flies half the steps: the first 100 expert rows are protected, beyond them the ring
    writes over every row in turn, so the expert's rows hold about the stream's share, and no more."""
    buf = ReplayBuffer(CAPACITY, OBS_DIM, UdwerWeighting(0.5, 2.0, 0.3), ExpertShareSampler(CAPACITY, 0.3),
                       protected_expert_rows=100)
    caplog.set_level(logging.INFO, logger="learner.replay")
    rng = np.random.default_rng(5)
    written = 0
    for chunk in chunks(rng, 20 * CAPACITY, 0.5):
        buf.add(chunk)
        written += int(np.count_nonzero(chunk.source != 0))
    assert buf.size == CAPACITY and buf.expert_rows == pytest.approx(CAPACITY / 2, abs=CAPACITY / 8)
    assert buf.expert_rows == np.count_nonzero(buf.expert) and buf.expert_rows + buf.expert_rows_lost == written
    assert buf.expert_rows_lost > 5 * CAPACITY
    assert "the ring writes over them too" in caplog.text


def test_the_prioritised_sampler_keeps_the_experts_priorities_as_the_ring_passes_them():
    sampler = PrioritizedSampler(CAPACITY, 0.6, 0.4, 1000, 0.01, 5.0)
    buf = ReplayBuffer(CAPACITY, OBS_DIM, UdwerWeighting(0.5, 2.0, 0.3), sampler, protected_expert_rows=CAPACITY // 2)
    rng = np.random.default_rng(6)
    buf.add(make_chunk(np.ones(30, np.float32), np.ones(30, bool), rng=rng))
    sampler.prioritize(np.arange(30), np.full(30, 7.0))
    for chunk in chunks(rng, 4 * CAPACITY, 0.0, start_seq=1):
        buf.add(chunk)
    expert = np.flatnonzero(buf.expert)
    assert list(expert) == list(range(30))
    np.testing.assert_allclose(sampler.tree.get(expert), 7.01**0.6)
    assert sampler.tree.total == pytest.approx(float(sampler.tree.get(np.arange(CAPACITY)).sum()))


def small_replay(*overrides: str) -> ReplayBuffer:
    return ReplayBuffer.for_run(load_config(overrides=[f"learner.buffer_size={CAPACITY}", *overrides]), OBS_DIM)


def test_a_checkpoint_brings_back_the_protected_ring_and_it_goes_on_as_if_never_stopped(tmp_path):
    rng = np.random.default_rng(7)
    buf = small_replay()
    assert buf.protected_expert_rows == CAPACITY // 2
    expert_then_machine(buf, rng, 70, 2 * CAPACITY)
    for chunk in chunks(rng, 3 * CAPACITY, 0.1, start_seq=50):
        buf.add(chunk)
    write_checkpoint(tmp_path / "replay.ckpt", buf.state_dict())
    restored = small_replay()
    restored.load_state_dict(read_checkpoint(tmp_path / "replay.ckpt"))
    later = list(chunks(rng, 2 * CAPACITY, 0.1, start_seq=500))
    for chunk in later:
        buf.add(chunk)
        restored.add(chunk)
    for name, column in buf.columns.items():
        np.testing.assert_array_equal(restored.columns[name], column, err_msg=name)
    np.testing.assert_array_equal(restored.expert, buf.expert)
    assert restored.figures() == buf.figures() and buf.figures()["expert_rows"] >= 70
    assert (restored.cursor, restored.size, restored.inserted) == (buf.cursor, buf.size, buf.inserted)
    assert vars(restored.weighting) == pytest.approx(vars(buf.weighting), rel=1e-12)
    np.testing.assert_array_equal(restored.sampler.members[: restored.sampler.n_h], buf.sampler.members[: buf.sampler.n_h])
    got, want = restored.sample(64, np.random.default_rng(8)), buf.sample(64, np.random.default_rng(8))
    np.testing.assert_array_equal(got.index, want.index)
    np.testing.assert_array_equal(got.weight, want.weight)


def test_a_replay_snapshot_with_an_attribute_this_code_lacks_is_refused_by_name(tmp_path):
    buf = small_replay()
    expert_then_machine(buf, np.random.default_rng(9), 20, CAPACITY)
    state = buf.state_dict()
    state["sampler"]["protected_members"] = np.zeros(3)
    with pytest.raises(ValueError, match="ExpertShareSampler has no protected_members"):
        small_replay().load_state_dict(state)


def test_the_protected_share_is_a_validated_setting_and_zero_is_a_plain_ring():
    assert small_replay("learner.protected_expert_share=0").protected_expert_rows == 0
    assert small_replay("learner.protected_expert_share=0.25").protected_expert_rows == CAPACITY // 4
    with pytest.raises(ConfigError, match=r"learner\.protected_expert_share = 1\.0"):
        load_config(overrides=["learner.protected_expert_share=1.0"])
