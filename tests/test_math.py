"""The mathematics and the small stateful pieces, checked against brute-force / hand computations."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch
from torch import nn

from actors.control import ControlTransfer
from actors.outbox import Outbox
from actors.policy import NumpyQNetwork
from actors.uncertainty import decision_uncertainty
from deploy.summary import trust_rows
from expert_service.backends import Answer, HeuristicExpert, NoisyExpert
from expert_service.dataset import AnswerRecorder, load_dataset
from learner.accounting import ActorLedger
from learner.ddqn import DDQN, double_q_target
from learner.imitation import ImitationPolicy
from learner.network import QNetwork
from learner.rate_limiter import RateLimiter
from learner.replay import ReplayBuffer
from learner.sampling import ExpertShareSampler, PrioritizedSampler, UniformSampler, make_sampler
from learner.trust import ExpertTrust
from learner.weighting import Eq5Weighting, UdwerWeighting, UniformWeighting, make_weighting
from protocol.codec import decode
from protocol.config import Config
from protocol.messages import SOURCES, InterventionRequest, Transition, TransitionChunk
from protocol.methods import METHODS

OBS_DIM = 3



def expert_sources(expert: np.ndarray) -> np.ndarray:
    """The source column for ``expert`` flags: the agent's code where False, the expert sources (human,
    heuristic, noisy) in turn where True, so every non-agent source counts as the expert's."""
    expert = np.asarray(expert, bool)
    return np.where(expert, 1 + np.arange(len(expert)) % (len(SOURCES) - 1), SOURCES.index("agent")).astype(np.int8)


def make_chunk(b: np.ndarray, expert: np.ndarray, seq: int = 0, rng=None) -> TransitionChunk:
    """A valid chunk with the given b / expert rows; other columns get generic valid values."""
    rng = rng or np.random.default_rng(0)
    n = len(b)
    known = dict(
        obs=rng.normal(size=(n, OBS_DIM)).astype(np.float32),
        action=rng.integers(0, 4, n).astype(np.int64),
        reward=rng.normal(size=n).astype(np.float32),
        next_obs=rng.normal(size=(n, OBS_DIM)).astype(np.float32),
        terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool),
        b=np.asarray(b, np.float32),
        source=expert_sources(expert),
        agent_action=rng.integers(0, 4, n).astype(np.int64),
        policy_version=np.zeros(n, np.int64),
        episode=np.zeros(n, np.int64),
    )
    fields = {"actor_id": 0, "seq": seq}
    for name, spec in TransitionChunk.SCHEMA.items():
        if name in fields:
            continue
        if name in known:
            fields[name] = known[name]
            continue
        kind = np.dtype(spec.dtype).kind
        fields[name] = (np.full(n, 0.99, spec.dtype) if kind == "f"
                        else np.zeros(n, bool) if kind == "b" else np.zeros(n, spec.dtype))
    return TransitionChunk(**fields)


# =============================================================== (a) eq. 1 decision uncertainty


def brute_force_eq1(q_samples: np.ndarray, action: int, scalar: str, tau_inv: float) -> float:
    """Var[a] = τ⁻¹I + (1/M) Σ_m f_m f_mᵀ − E[a] E[a]ᵀ with explicit loops; then the chosen scalar."""
    M, A = q_samples.shape
    second = [[0.0] * A for _ in range(A)]
    mean = [0.0] * A
    for m in range(M):
        for i in range(A):
            mean[i] += float(q_samples[m, i]) / M
            for j in range(A):
                second[i][j] += float(q_samples[m, i]) * float(q_samples[m, j]) / M
    cov = [[(tau_inv if i == j else 0.0) + second[i][j] - mean[i] * mean[j] for j in range(A)] for i in range(A)]
    if scalar == "chosen":
        return cov[action][action]
    return sum(cov[i][i] for i in range(A)) / A


@pytest.mark.parametrize("scalar", ["chosen", "mean"])
@pytest.mark.parametrize("tau_inv", [0.0, 0.37])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_decision_uncertainty_matches_brute_force_eq1(scalar, tau_inv, seed):
    rng = np.random.default_rng(seed)
    q = (rng.normal(size=(9, 4)) * rng.uniform(0.1, 5, size=4) + rng.normal(size=4) * 20).astype(np.float32)
    for action in range(4):
        got = decision_uncertainty(q, action, scalar, tau_inv)
        want = brute_force_eq1(q, action, scalar, tau_inv)
        assert got == pytest.approx(want, rel=1e-6, abs=1e-9)


def test_decision_uncertainty_scalars_differ_and_tau_shifts():
    q = np.array([[0.0, 10.0], [0.0, 14.0], [0.0, 12.0]])
    # chosen action 0 never varies; action 1 has population variance 8/3
    assert decision_uncertainty(q, 0, "chosen") == pytest.approx(0.0)
    assert decision_uncertainty(q, 1, "chosen") == pytest.approx(8 / 3)
    assert decision_uncertainty(q, 0, "mean") == pytest.approx(4 / 3)
    assert decision_uncertainty(q, 0, "chosen", tau_inv=0.5) == pytest.approx(0.5)
    assert decision_uncertainty(q, 1, "mean", tau_inv=0.5) == pytest.approx(4 / 3 + 0.5)


def test_decision_uncertainty_identical_passes_give_tau_and_never_negative():
    q = np.tile(np.array([[1e6 + 0.1, -3.3, 7.0]], np.float32), (10, 1))
    for scalar in ("chosen", "mean"):
        assert decision_uncertainty(q, 0, scalar, 0.0) >= 0.0
        assert decision_uncertainty(q, 0, scalar, 0.25) == pytest.approx(0.25, abs=1e-3)


def test_decision_uncertainty_unknown_scalar():
    with pytest.raises(ValueError):
        decision_uncertainty(np.zeros((3, 2)), 0, "max")


# =============================================================== (b) weights over the ring buffer


def brute_eq5(b: np.ndarray, expert: np.ndarray) -> np.ndarray:
    """ω_i of eq. 5 from scratch (they sum to 1)."""
    n = len(b)
    n_h = int(expert.sum())
    n_m = n - n_h
    inv = 1.0 / np.maximum(b.astype(np.float64), 1e-8)
    inv_sum = inv[~expert].sum()
    out = np.empty(n)
    for i in range(n):
        out[i] = 1.0 / n if expert[i] else inv[i] / inv_sum * n_m / n
    return out


def brute_udwer(b, expert, alpha, clip, h):
    """N·ω_i of UdwerWeighting as its docstring and code define it, from scratch."""
    n = len(b)
    n_h = int(expert.sum())
    n_m = n - n_h
    logb = np.log(np.maximum(b.astype(np.float64), 1e-8))
    g = math.exp(logb[~expert].mean()) if n_m else 1.0
    share = max(h, n_h / n) if n_h else 0.0
    r = {i: min(max((float(b[i]) / g) ** (-alpha), 1.0 / clip), clip) for i in range(n) if not expert[i]}
    r_mean = sum(r.values()) / len(r) if r else 1.0
    out = np.empty(n)
    for i in range(n):
        if expert[i]:
            out[i] = share * n / n_h
        else:
            out[i] = r[i] / r_mean * (1.0 - share) * n / n_m
    return out


def feed(weighting, capacity=50, n_chunks=60, seed=0, check=None, expert_p=0.2, sampler=None):
    """Feed many chunks into a small ring buffer (overwriting several times); ``check`` after each."""
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(capacity, OBS_DIM, weighting, sampler)
    all_b, all_h = [], []
    for k in range(n_chunks):
        n = int(rng.integers(1, 17))
        b = rng.lognormal(-1.0, 1.5, n).astype(np.float32)
        expert = rng.random(n) < expert_p
        buf.add(make_chunk(b, expert, seq=k, rng=rng))
        all_b.append(b)
        all_h.append(expert)
        if check is not None:
            check(buf)
    all_b, all_h = np.concatenate(all_b), np.concatenate(all_h)
    assert buf.inserted == len(all_b)
    assert buf.inserted > 4 * capacity            # it has wrapped several times
    return buf, all_b, all_h


def test_ring_buffer_holds_exactly_the_last_capacity_rows():
    buf, all_b, all_h = feed(UniformWeighting())
    cap = buf.capacity
    assert buf.size == cap
    for k in range(len(all_b) - cap, len(all_b)):
        assert buf.columns["b"][k % cap] == all_b[k]
        assert buf.expert[k % cap] == all_h[k]
    assert buf.cursor == len(all_b) % cap
    assert buf.expert_fraction == pytest.approx(all_h[-cap:].mean())


def counts_match(weighting, buf):
    h = buf.expert[: buf.size]
    assert weighting.n_h == int(h.sum())
    assert weighting.n_m == int((~h).sum())


def test_eq5_incremental_equals_brute_force_and_sums_to_one():
    w = Eq5Weighting()

    def check(buf):
        counts_match(w, buf)
        b, h = buf.columns["b"][: buf.size], buf.expert[: buf.size]
        got = w.weights(b, h).astype(np.float64) / buf.size
        np.testing.assert_allclose(got, brute_eq5(b, h), rtol=1e-5, atol=1e-12)
        assert got.sum() == pytest.approx(1.0, rel=1e-5)

    buf, _, _ = feed(w, check=check)
    # the weights are per entry: a sampled batch gets the same values for the same indices
    batch = buf.sample(32, np.random.default_rng(5))
    ref = brute_eq5(buf.columns["b"][: buf.size], buf.expert[: buf.size]) * buf.size
    np.testing.assert_allclose(batch.weight, ref[batch.index], rtol=1e-5)


def test_eq5_lower_uncertainty_gets_more_weight_and_experts_equal():
    w = Eq5Weighting()
    buf, _, _ = feed(w)
    b, h = buf.columns["b"][: buf.size], buf.expert[: buf.size]
    ws = w.weights(b, h)
    np.testing.assert_allclose(ws[h], 1.0, rtol=1e-6)
    m = ~h
    order = np.argsort(b[m])
    assert np.all(np.diff(ws[m][order]) <= 1e-6 * ws[m].max())   # non-increasing in b


@pytest.mark.parametrize("weighting", [UdwerWeighting(0.5, 2.0, 0.3), Eq5Weighting(), UniformWeighting()])
def test_weights_of_batches_as_rows_equal_each_batch_alone(weighting):
    rng = np.random.default_rng(4)
    weighting.insert(rng.random(500).astype(np.float32) + 1e-3, rng.random(500) < 0.1)
    b = rng.random((5, 32)).astype(np.float32) + 1e-3
    expert = rng.random((5, 32)) < 0.2
    expert[1], expert[3] = True, False
    together = weighting.weights(b, expert)
    assert together.shape == (5, 32)
    for row in range(5):
        np.testing.assert_allclose(together[row], weighting.weights(b[row], expert[row]), rtol=1e-6)


@pytest.mark.parametrize("alpha,clip,share", [(0.5, 2.0, 0.3), (1.0, 3.0, 0.05), (2.0, 1.5, 0.5)])
def test_udwer_incremental_equals_brute_force(alpha, clip, share):
    w = UdwerWeighting(alpha, clip, share)

    def check(buf):
        counts_match(w, buf)
        b, h = buf.columns["b"][: buf.size], buf.expert[: buf.size]
        np.testing.assert_allclose(w.weights(b, h), brute_udwer(b, h, alpha, clip, share), rtol=1e-4)

    feed(w, check=check)


@pytest.mark.parametrize("alpha,clip,share", [(0.5, 2.0, 0.3), (1.0, 3.0, 0.05), (2.0, 1.5, 0.5)])
def test_udwer_machine_weights_bounded_by_clip(alpha, clip, share):
    w = UdwerWeighting(alpha, clip, share)
    buf, _, _ = feed(w, seed=3)
    b, h = buf.columns["b"][: buf.size], buf.expert[: buf.size]
    ws = w.weights(b, h).astype(np.float64)
    machine = ws[~h]
    assert machine.size > 10
    assert machine.max() / machine.min() <= clip * clip * (1 + 1e-5)
    # normalised over the batch: the machine rows average exactly their share's per-entry weight
    typical = (1.0 - max(share, h.sum() / buf.size)) * buf.size / machine.size
    assert machine.mean() == pytest.approx(typical, rel=1e-5)
    # the bound is actually reached with this spread of b (so the clip is exercised)
    assert machine.max() / machine.min() > clip


@pytest.mark.parametrize("alpha,clip,share", [(0.5, 2.0, 0.3), (1.0, 3.0, 0.3), (2.0, 1.5, 0.2)])
def test_udwer_expert_share_at_least_h(alpha, clip, share):
    """Docstring: "the expert set D_h gets at least a share h of the total weight"."""
    w = UdwerWeighting(alpha, clip, share)
    buf, _, _ = feed(w, seed=1, expert_p=0.05)
    b, h = buf.columns["b"][: buf.size], buf.expert[: buf.size]
    assert 0 < h.sum() < share * buf.size            # rare expert: the share floor must lift D_h
    ws = w.weights(b, h).astype(np.float64)
    assert ws[h].sum() / ws.sum() >= share - 1e-6


@pytest.mark.parametrize("alpha,clip,share", [(0.5, 2.0, 0.3), (1.0, 3.0, 0.05)])
def test_udwer_weights_average_one_over_buffer(alpha, clip, share):
    """Module docstring: the returned N·ω_i "average 1 over the whole buffer" (Σ ω = 1)."""
    w = UdwerWeighting(alpha, clip, share)
    buf, _, _ = feed(w, seed=1)
    b, h = buf.columns["b"][: buf.size], buf.expert[: buf.size]
    assert w.weights(b, h).astype(np.float64).mean() == pytest.approx(1.0, rel=1e-4)


@pytest.mark.parametrize("algo,sampler,weighting", [
    ("udwer", ExpertShareSampler, UdwerWeighting), ("eq5", UniformSampler, Eq5Weighting),
    ("uniform", UniformSampler, UniformWeighting), ("phil", PrioritizedSampler, UniformWeighting),
    ("ddqn", UniformSampler, UniformWeighting)])
def test_each_algorithm_gets_the_replay_its_name_promises(algo, sampler, weighting):
    cfg = Config()
    method = METHODS[algo]
    assert type(make_sampler(method.sampler, cfg)) is sampler
    assert type(make_weighting(method.weighting, cfg)) is weighting


def test_an_unknown_replay_part_is_refused_by_name():
    with pytest.raises(ValueError, match="no sampler 'td3'"):
        make_sampler("td3", Config())
    with pytest.raises(ValueError, match="no weighting 'td3'"):
        make_weighting("td3", Config())


def test_expert_share_sampler_tracks_the_expert_rows_of_the_ring():
    sampler = ExpertShareSampler(50, 0.3)

    def check(buf):
        assert sorted(sampler.members[: sampler.n_h]) == list(np.flatnonzero(buf.expert[: buf.size]))
        assert np.all(sampler.slot[sampler.members[: sampler.n_h]] == np.arange(sampler.n_h))
        assert np.count_nonzero(sampler.slot >= 0) == sampler.n_h

    feed(UdwerWeighting(0.5, 2.0, 0.3), sampler=sampler, check=check)


def batch_expert_shares(buf, batches=400, seed=0):
    rng = np.random.default_rng(seed)
    shares, means = [], []
    for _ in range(batches):
        batch = buf.sample(64, rng)
        w = batch.weight.astype(np.float64)
        shares.append(w[batch.expert].sum() / w.sum())
        means.append(np.mean(w * buf.columns["b"][batch.index]))
    return np.array(shares), np.array(means)


@pytest.mark.parametrize("share", [0.3, 0.5])
def test_expert_share_sampler_gives_every_batch_the_share_with_the_same_expected_loss(share):
    """The sampler draws share h of each batch from D_h; the loss weights average as eq. 6's do."""
    sampled_buf, _, _ = feed(UdwerWeighting(0.5, 2.0, share), capacity=400, n_chunks=200, seed=2, expert_p=0.03,
                             sampler=ExpertShareSampler(400, share))
    uniform_buf, _, _ = feed(UdwerWeighting(0.5, 2.0, share), capacity=400, n_chunks=200, seed=2, expert_p=0.03)
    h = sampled_buf.expert[: sampled_buf.size]
    assert 0 < h.sum() < 0.1 * sampled_buf.size
    b = sampled_buf.columns["b"][: sampled_buf.size].astype(np.float64)
    exact = np.mean(brute_udwer(b.astype(np.float32), h, 0.5, 2.0, share) * b)

    shares, means = batch_expert_shares(sampled_buf)
    assert np.all(np.abs(shares - share) < 0.05)
    assert means.mean() == pytest.approx(exact, rel=0.05)
    batch = sampled_buf.sample(64, np.random.default_rng(9))
    np.testing.assert_allclose(batch.weight[batch.expert], 1.0, rtol=1e-5)
    assert batch.weight.max() <= 2.0 * 2.0

    uniform_shares, uniform_means = batch_expert_shares(uniform_buf)
    assert uniform_means.mean() == pytest.approx(exact, rel=0.15)
    assert np.mean(uniform_shares == 0) > 0.05          # uniform batches often hold no expert row
    assert shares.std() < uniform_shares.std() / 5
    assert means.std() < uniform_means.std()


def test_trust_scales_the_expert_share_of_every_batch_and_its_weight():
    """With trust T the udwer batches draw h·T of their rows from D_h, and the loss weights still average
    as eq. 6's do under the weighting of share h·T."""
    share, trust = 0.5, 0.4
    buf, _, _ = feed(UdwerWeighting(0.5, 2.0, share), capacity=400, n_chunks=200, seed=2, expert_p=0.03,
                     sampler=ExpertShareSampler(400, share))
    buf.scale_expert_share(trust)
    assert buf.weighting.expert_scale == buf.sampler.expert_scale == trust
    h = buf.expert[: buf.size]
    b = buf.columns["b"][: buf.size].astype(np.float64)
    exact = np.mean(brute_udwer(b.astype(np.float32), h, 0.5, 2.0, share * trust) * b)
    shares, means = batch_expert_shares(buf)
    assert np.all(np.abs(shares - share * trust) < 0.05)
    assert means.mean() == pytest.approx(exact, rel=0.05)
    ws = buf.weighting.weights(b.astype(np.float32), h).astype(np.float64)
    assert ws[h].sum() / ws.sum() == pytest.approx(share * trust, rel=1e-5)


def test_trust_is_a_running_share_of_the_expert_rows_that_pass():
    trust = ExpertTrust(horizon=10)
    assert trust.value == 1.0 and trust.figures()["pass_share"] is None
    assert not trust.observe(0, 0, 1)
    assert trust.value == 1.0 and trust.rows == 0
    trust.observe(3, 4, 2)
    assert trust.value == trust.lowest == pytest.approx(1.0 + (0.75 - 1.0) / 10)
    for update in range(200):
        assert not trust.observe(1, 5, update + 3)
    assert trust.value == pytest.approx(0.2, abs=1e-6)
    assert trust.figures() == {"value": trust.value, "lowest": trust.value, "passed": 203, "rows": 1004,
                               "pass_share": 203 / 1004, "q_filter": False, "filter_since_update": None}
    for update in range(50):
        trust.observe(4, 4, update + 203)
    assert trust.value > 0.9 and trust.figures()["lowest"] == pytest.approx(0.2, abs=1e-6)


def test_the_filter_comes_on_once_at_the_update_whose_verdicts_take_the_trust_below_its_floor():
    """T after n updates of which none pass: 0.9^n; it is below 0.6 first at n = 5 (0.59)."""
    trust = ExpertTrust(horizon=10, engage_below=0.6)
    engaged = [trust.observe(0, 4, update) for update in range(1, 9)]
    assert engaged == [False] * 4 + [True] + [False] * 3
    assert trust.filtering and trust.figures()["filter_since_update"] == 5
    always = ExpertTrust(horizon=10, filtering=True)
    assert not always.observe(0, 4, 1) and always.figures()["filter_since_update"] == 0


def test_the_end_of_run_table_shows_the_trust_its_lowest_and_when_the_filter_came_on():
    trust = ExpertTrust(horizon=10, engage_below=0.6)
    for update in range(1, 9):
        trust.observe(0, 4, update)
    trust.observe(4, 4, 9)
    assert dict(trust_rows({"expert_trust": trust.figures()}))["expert trust"] == (
        f"{trust.value:.3f} (lowest {0.9 ** 8:.3f}); 11.1 % of 36 verdicts passed; Q-filter on since update 5")
    old = {k: v for k, v in ExpertTrust(10).figures().items() if k != "lowest"}
    assert trust_rows({"expert_trust": old}) == [] and trust_rows({"expert_trust": None}) == []
    old.update(rows=10, passed=10, pass_share=1.0)
    assert trust_rows({"expert_trust": old}) == [("expert trust", "1.000; 100.0 % of 10 verdicts passed; Q-filter off")]


def test_expert_share_sampler_is_uniform_once_the_expert_share_is_large():
    sampler = ExpertShareSampler(50, 0.3)
    buf, _, _ = feed(UdwerWeighting(0.5, 2.0, 0.3), sampler=sampler, expert_p=0.6)
    assert sampler.n_h >= 0.3 * buf.size
    idx, importance = sampler.sample(buf.size, 1000, np.random.default_rng(0), 0)
    np.testing.assert_array_equal(importance, 1.0)
    assert buf.expert[idx].mean() == pytest.approx(buf.expert_fraction, abs=0.05)


def test_several_batches_per_call_are_batches_of_the_sampler():
    capacity, share, rows, count = 5000, 0.3, 50, 400
    buf = ReplayBuffer(capacity, OBS_DIM, UdwerWeighting(0.5, 2.0, share), ExpertShareSampler(capacity, share))
    rng = np.random.default_rng(2)
    for seq in range(capacity // 100):
        buf.add(make_chunk(rng.random(100) + 0.1, rng.random(100) < 0.05, seq, rng))
    n_h = int(buf.expert.sum())
    batches = buf.sample_many(rows, count, np.random.default_rng(4))
    assert len(batches) == count
    expert_rows = np.array([batch.expert.sum() for batch in batches])
    assert set(expert_rows) <= {int(share * rows), int(share * rows) + 1}
    assert expert_rows.mean() == pytest.approx(share * rows, abs=0.1)
    for batch in batches:
        np.testing.assert_array_equal(batch.expert, buf.expert[batch.index])
        np.testing.assert_array_equal(batch.obs, buf.columns["obs"][batch.index])
        importance = np.where(batch.expert, n_h / (share * capacity), (capacity - n_h) / ((1 - share) * capacity))
        np.testing.assert_allclose(batch.weight, buf.weighting.weights(buf.columns["b"][batch.index], batch.expert) * importance,
                                   rtol=1e-6)
    drawn = np.concatenate([batch.index for batch in batches])
    machine = drawn[~buf.expert[drawn]]
    expected_distinct = (capacity - n_h) * (1 - np.exp(-len(machine) / (capacity - n_h)))
    assert len(np.unique(machine)) == pytest.approx(expected_distinct, rel=0.05)
    uniform = ReplayBuffer(capacity, OBS_DIM, UniformWeighting())
    uniform.add(make_chunk(np.ones(100), np.zeros(100, bool)))
    assert [b.index.shape for b in uniform.sample_many(rows, 3, rng)] == [(rows,)] * 3


@pytest.mark.parametrize("trainer", ["ddqn", "imitation"])
def test_learning_rate_falls_linearly_then_stays(trainer):
    """The k-th update (from 0) runs at the schedule's value after k updates, for the DDQN and the
    imitation policy alike: the first at ``lr``, the 11th and later at ``lr_end``."""
    if trainer == "ddqn":
        model = DDQN(OBS_DIM, 4, [8], 0.0, 1e-3, "huber", 10.0, 100, seed=0, lr_end=2e-4, lr_decay_updates=10)
    else:
        model = ImitationPolicy(OBS_DIM, 4, [8], 0.0, 1e-3, 10.0, seed=0, lr_end=2e-4, lr_decay_updates=10)
    buf, _, _ = feed(UniformWeighting(), seed=4, expert_p=1.0)
    rng = np.random.default_rng(0)
    seen = []
    for _ in range(14):
        model.update(buf.sample(16, rng))
        seen.append(model.flat.optimizer.lr)
    np.testing.assert_allclose(seen[:11], 1e-3 - 8e-5 * np.arange(11), rtol=1e-9)
    np.testing.assert_allclose(seen[11:], 2e-4, rtol=1e-9)
    assert DDQN(OBS_DIM, 4, [8], 0.0, 1e-3, "huber", 10.0, 100, seed=0).learning_rate() == 1e-3


def test_udwer_no_experts_no_machines_edge_cases():
    w = UdwerWeighting(0.5, 2.0, 0.3)
    b = np.array([0.1, 1.0, 10.0], np.float32)
    w.insert(b, np.zeros(3, bool))
    ws = w.weights(b, np.zeros(3, bool))
    # g = 1, r = b^-0.5 clipped to [0.5, 2] = [2, 1, 0.5], normalised by its mean 7/6
    np.testing.assert_allclose(ws, np.array([2.0, 1.0, 0.5]) * 6 / 7, rtol=1e-5)
    w2 = UdwerWeighting(0.5, 2.0, 0.3)
    w2.insert(b, np.ones(3, bool))
    np.testing.assert_allclose(w2.weights(b, np.ones(3, bool)), 1.0, rtol=1e-6)


def test_uniform_incremental_counts_and_weights():
    w = UniformWeighting()

    def check(buf):
        counts_match(w, buf)
        b, h = buf.columns["b"][: buf.size], buf.expert[: buf.size]
        ws = w.weights(b, h)
        assert ws.shape == (buf.size,)
        np.testing.assert_array_equal(ws, 1.0)
        assert (ws / buf.size).sum() == pytest.approx(1.0)

    feed(w, check=check)


# =============================================================== (c) numpy policy vs torch network


def torch_net(obs_dim, n_actions, hidden, dropout, seed, layer_norm=False):
    torch.manual_seed(seed)
    net = QNetwork(obs_dim, n_actions, hidden, dropout, layer_norm)
    with torch.no_grad():   # non-trivial biases so a bias-layout bug would show
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    return net.eval()


@pytest.mark.parametrize("layer_norm", [False, True], ids=["plain", "layer_norm"])
@pytest.mark.parametrize("hidden", [[16], [32, 16], [8, 8, 8]])
def test_numpy_q_values_equal_torch_eval_forward(hidden, layer_norm):
    net = torch_net(6, 4, hidden, 0.2, seed=len(hidden), layer_norm=layer_norm)
    assert len(net.export()) == 2 + (4 if layer_norm else 2) * len(hidden)
    np_net = NumpyQNetwork(net.export(), 0.2, layer_norm)
    assert (np_net.obs_dim, np_net.n_actions) == (6, 4)
    obs = np.random.default_rng(0).normal(size=(7, 6)).astype(np.float32)
    with torch.no_grad():
        ref = net(torch.from_numpy(obs)).numpy()
    got = np_net.q_values(obs)
    assert got.shape == (7, 4)
    np.testing.assert_allclose(got, ref, atol=1e-5, rtol=0)
    single = np_net.q_values(obs[2])
    assert single.shape == (4,)
    np.testing.assert_allclose(single, ref[2], atol=1e-5, rtol=0)


@pytest.mark.parametrize("layer_norm", [False, True], ids=["plain", "layer_norm"])
def test_numpy_q_values_use_weights_through_the_wire(layer_norm):
    """export() → PolicyWeights → encode/decode → NumpyQNetwork still equals the torch forward."""
    from protocol.codec import encode
    from protocol.messages import PolicyWeights

    net = torch_net(5, 3, [12, 7], 0.1, seed=4, layer_norm=layer_norm)
    msg = decode(encode(PolicyWeights(version=1, env_steps=0, updates=0, dropout=0.1, params=net.export(),
                                      final=False, layer_norm=layer_norm)), PolicyWeights)
    assert msg.layer_norm is layer_norm
    obs = np.random.default_rng(2).normal(size=(4, 5)).astype(np.float32)
    with torch.no_grad():
        ref = net(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(NumpyQNetwork.from_weights(msg).q_values(obs), ref, atol=1e-5, rtol=0)


def test_mc_passes_with_layer_norm_are_the_torch_network_with_the_same_masks():
    """The batched MC pass of a LayerNorm network, its masks redrawn from the documented layout of the
    draws (per observation, M + 1 rows of the hidden widths' 16-bit words, row 0 unmasked), equals the
    torch network in train mode with those masks scaled by 1/q; row 0 is the eval forward."""
    hidden, passes, n, dropout = [16, 12], 5, 3, 0.3
    net = torch_net(6, 4, hidden, dropout, seed=6, layer_norm=True)
    np_net = NumpyQNetwork(net.export(), dropout, layer_norm=True)
    obs = np.random.default_rng(3).normal(size=(n, 6)).astype(np.float32)
    det, mc = np_net.mc_q_values_batch(obs, passes, np.random.default_rng(8))
    total = sum(hidden)
    draws = np.frombuffer(np.random.default_rng(8).bytes(2 * n * (passes + 1) * total), np.uint16)
    keep = (draws.reshape(n, passes + 1, total)[:, 1:] < np_net.keep_below).astype(np.float32).reshape(-1, total)
    masks = iter([torch.from_numpy(keep[:, :16]), torch.from_numpy(keep[:, 16:])])
    x = torch.from_numpy(np.repeat(obs, passes, axis=0))
    with torch.no_grad():
        for layer in net.body:
            x = x * next(masks) / np_net.keep if isinstance(layer, nn.Dropout) else layer(x)
        ref_det = net(torch.from_numpy(obs)).numpy()
    assert 0.1 < 1 - keep.mean() < 0.5
    np.testing.assert_allclose(mc.reshape(-1, 4), x.numpy(), atol=1e-5, rtol=0)
    np.testing.assert_allclose(det, ref_det, atol=1e-5, rtol=0)


def mc_q_values(net: NumpyQNetwork, obs: np.ndarray, passes: int, rng: np.random.Generator):
    """The batched pass of one observation: Q without dropout (A,) and the M samples (M, A)."""
    q_det, q_mc = net.mc_q_values_batch(np.asarray(obs)[None], passes, rng)
    return q_det[0], q_mc[0]


def identity_net(d: int, dropout: float) -> NumpyQNetwork:
    eye = np.eye(d, dtype=np.float32)
    return NumpyQNetwork([eye, np.zeros(d, np.float32), eye, np.zeros(d, np.float32)], dropout)


def test_mc_passes_drop_units_at_rate_p_and_rescale_by_keep():
    p, d, passes = 0.25, 6, 2000
    net = identity_net(d, p)
    x = np.arange(1, d + 1, dtype=np.float32)
    _, samples = mc_q_values(net, x, passes, np.random.default_rng(0))
    assert samples.shape == (passes, d)
    dropped = samples == 0
    kept_values = np.where(dropped, x / (1 - p), samples)
    np.testing.assert_allclose(kept_values, np.broadcast_to(x / (1 - p), samples.shape), rtol=1e-6)
    assert dropped.mean() == pytest.approx(p, abs=0.02)


def test_mc_q_values_row0_is_the_deterministic_output():
    """Docstring: the first result is "Q(s, ·) with dropout off"; runner.py takes argmax of it."""
    net = identity_net(4, 0.5)
    x = np.array([1.0, 2.0, 3.0, 4.0], np.float32)
    det, _ = mc_q_values(net, x, 5, np.random.default_rng(0))
    np.testing.assert_allclose(det, net.q_values(x), atol=1e-6)
    rand = torch_net(6, 4, [32, 16], 0.3, seed=9)
    np_net = NumpyQNetwork(rand.export(), 0.3)
    obs = np.random.default_rng(1).normal(size=6).astype(np.float32)
    det, _ = mc_q_values(np_net, obs, 10, np.random.default_rng(0))
    np.testing.assert_allclose(det, np_net.q_values(obs), atol=1e-5)


def test_mc_passes_differ_and_mean_approaches_deterministic():
    net = torch_net(6, 4, [64], 0.2, seed=3)   # one hidden layer: E over masks is exactly the eval output
    np_net = NumpyQNetwork(net.export(), 0.2)
    obs = np.random.default_rng(7).normal(size=6).astype(np.float32)
    passes = 4000
    _, samples = mc_q_values(np_net, obs, passes, np.random.default_rng(0))
    assert samples.shape == (passes, 4)
    assert np.all(samples.std(axis=0) > 1e-4)
    assert len(np.unique(samples[:, 0])) > passes // 2
    ref = np_net.q_values(obs)
    sem = samples.std(axis=0) / math.sqrt(passes)
    assert np.all(np.abs(samples.mean(axis=0) - ref) < 5 * sem + 1e-4)
    # and roughly for a deeper network
    deep = NumpyQNetwork(torch_net(6, 4, [64, 64], 0.1, seed=5).export(), 0.1)
    _, s2 = mc_q_values(deep, obs, passes, np.random.default_rng(1))
    scale = np.abs(deep.q_values(obs)).max() + s2.std(axis=0).max()
    assert np.abs(s2.mean(axis=0) - deep.q_values(obs)).max() < 0.1 * scale


def test_mc_passes_are_reproducible_per_rng_and_zero_dropout_is_deterministic():
    np_net = NumpyQNetwork(torch_net(6, 4, [16, 16], 0.2, seed=1).export(), 0.2)
    obs = np.ones(6, np.float32)
    _, a = mc_q_values(np_net, obs, 8, np.random.default_rng(42))
    _, b = mc_q_values(np_net, obs, 8, np.random.default_rng(42))
    _, c = mc_q_values(np_net, obs, 8, np.random.default_rng(43))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    zero = NumpyQNetwork(torch_net(6, 4, [16, 16], 0.2, seed=1).export(), 0.0)
    det, s = mc_q_values(zero, obs, 8, np.random.default_rng(0))
    np.testing.assert_allclose(s, np.broadcast_to(zero.q_values(obs), s.shape), atol=1e-6)
    np.testing.assert_allclose(det, zero.q_values(obs), atol=1e-6)


# =============================================================== (d) double-Q target


def linear(weight, bias) -> nn.Linear:
    layer = nn.Linear(len(weight[0]), len(weight))
    with torch.no_grad():
        layer.weight.copy_(torch.tensor(weight, dtype=torch.float32))
        layer.bias.copy_(torch.tensor(bias, dtype=torch.float32))
    return layer


def test_double_q_target_by_hand():
    online = linear([[1.0, 0.0], [0.0, 1.0], [0.6, 0.6]], [0.0, 0.0, 0.0])
    target = linear([[2.0, 0.0], [0.0, 3.0], [1.0, 1.0]], [0.1, 0.2, 0.3])
    next_obs = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0], [3.0, 1.0]])
    # online Q(s')  : [1, 0, .6]   [0, 2, 1.2]   [1, 1, 1.2]   [3, 1, 2.4]   → argmax 0, 1, 2, 0
    # target Q(s')  : [2.1,.2,.9]  [.1,6.2,2.3]  [2.1,3.2,2.3] [6.1,3.2,4.3] → at those: 2.1, 6.2, 2.3, 6.1
    # (row 2: the target's own max would be 3.2 — double Q must use the online argmax)
    reward = torch.tensor([1.0, -1.0, 0.5, 2.0])
    terminated = torch.tensor([0.0, 1.0, 0.0, 1.0])
    discount = torch.tensor([0.9, 0.9, 0.81, 0.729])
    y = double_q_target(online, target, reward, next_obs, terminated, discount)
    expected = [1 + 0.9 * 2.1, -1.0, 0.5 + 0.81 * 2.3, 2.0]
    # a constant γ still works by broadcasting
    y_const = double_q_target(online, target, reward, next_obs, terminated, torch.tensor(0.9))
    assert not y.requires_grad
    assert y.shape == (4,)
    np.testing.assert_allclose(y.numpy(), expected, rtol=1e-6)
    np.testing.assert_allclose(y_const.numpy(), [2.89, -1.0, 0.5 + 0.9 * 2.3, 2.0], rtol=1e-6)


def test_double_q_target_gamma_zero_and_all_terminal_give_reward():
    online = linear([[1.0, -1.0], [0.5, 2.0]], [0.3, -0.2])
    target = linear([[4.0, 1.0], [-2.0, 1.0]], [1.0, 2.0])
    next_obs = torch.randn(5, 2)
    reward = torch.randn(5)
    np.testing.assert_allclose(double_q_target(online, target, reward, next_obs, torch.zeros(5), torch.zeros(5)).numpy(),
                               reward.numpy(), rtol=1e-6)
    np.testing.assert_allclose(double_q_target(online, target, reward, next_obs, torch.ones(5), torch.ones(5)).numpy(),
                               reward.numpy(), rtol=1e-6)


# =============================================================== (e) rate limiter


def test_rate_limiter_updates_due_by_hand():
    rl = RateLimiter(ratio=0.5, warmup=100, tolerance=20)
    assert rl.updates_due(0, 0) == 0
    assert rl.updates_due(99, 0) == 0        # before warm-up
    assert rl.updates_due(100, 0) == 0
    assert rl.updates_due(110, 0) == 5       # (110 − 100) · 0.5
    assert rl.updates_due(111, 0) == 5       # 5.5 floors
    assert rl.updates_due(111, 3) == 2
    assert rl.updates_due(110, 5) == 0
    assert rl.updates_due(110, 9) == 0       # never negative
    rl2 = RateLimiter(ratio=4.0, warmup=0, tolerance=1)
    assert rl2.updates_due(3, 0) == 12
    assert rl2.updates_due(3, 10) == 2


def test_rate_limiter_insert_allowance_by_hand():
    rl = RateLimiter(ratio=0.5, warmup=100, tolerance=20)
    assert rl.insert_allowance(0) == 120
    assert rl.insert_allowance(10) == 100 + 20 + 20
    rl3 = RateLimiter(ratio=0.3, warmup=100, tolerance=20)
    assert rl3.insert_allowance(1) == 100 + 3 + 20      # int(1 / 0.3) = 3
    assert rl3.insert_allowance(3) == 100 + 10 + 20     # int(3 / 0.3) = int(9.999…) or 10
    assert RateLimiter(2.0, 0, 1).insert_allowance(7) == 0 + 3 + 1


@pytest.mark.parametrize("args", [(0, 10, 5), (-1.0, 10, 5), (1.0, -1, 5), (1.0, 10, 0)])
def test_rate_limiter_rejects_bad_parameters(args):
    with pytest.raises(ValueError):
        RateLimiter(*args)


def test_rate_limiter_keeps_replay_ratio_whatever_side_is_faster():
    for actor_burst, learner_burst in [(1000, 1), (1, 1000), (7, 3)]:
        rl = RateLimiter(ratio=0.5, warmup=100, tolerance=20)
        inserts = updates = 0
        for _ in range(3000):
            inserts = min(inserts + actor_burst, rl.insert_allowance(updates))
            updates += min(learner_burst, rl.updates_due(inserts, updates))
            assert inserts <= rl.insert_allowance(updates)
        if inserts > 100:
            assert abs(updates - (inserts - 100) * 0.5) <= 20 * 0.5 + 1


# =============================================================== (f) per-actor ledger


def test_ledger_in_order():
    led = ActorLedger()
    for seq in range(5):
        assert led.accept(seq, rows=10)
    assert (led.contiguous, led.stored, led.duplicates, led.gaps) == (5, 50, 0, 0)
    assert led.received == set()


def test_ledger_out_of_order_and_gaps():
    led = ActorLedger()
    assert led.accept(0, 4)
    assert led.accept(2, 4)
    assert led.accept(3, 4)
    assert led.contiguous == 1 and led.gaps == 1          # seq 1 missing
    assert led.accept(6, 4)
    assert led.gaps == 1 + 2                              # 1, 4, 5 missing
    assert led.accept(1, 4)
    assert led.contiguous == 4 and led.gaps == 2          # 4, 5 missing
    assert led.accept(5, 4) and led.accept(4, 4)
    assert led.contiguous == 7 and led.gaps == 0 and led.stored == 7 * 4


def test_ledger_duplicates():
    led = ActorLedger()
    assert led.accept(0, 3) and led.accept(1, 3) and led.accept(3, 3)
    assert not led.accept(0, 3)          # below contiguous
    assert not led.accept(1, 3)
    assert not led.accept(3, 3)          # above contiguous, already received
    assert led.duplicates == 3
    assert led.stored == 9               # duplicates store nothing
    assert led.contiguous == 2 and led.gaps == 1


def test_ledger_first_chunk_missing():
    led = ActorLedger()
    assert led.accept(5, 1)
    assert led.contiguous == 0 and led.gaps == 5


# =============================================================== (g) control transfer


def run_control(ctrl: ControlTransfer, bs) -> np.ndarray:
    acts = []
    for t, b in enumerate(bs):
        a = ctrl.expert_acts(float(b), t)
        ctrl.record_step(a)
        acts.append(a)
    return np.array(acts)


def test_fixed_mode_acts_iff_b_at_least_threshold():
    ctrl = ControlTransfer("fixed", 0.5, 0.3, 0.03, 100, 20, budget=10**9)
    bs = np.random.default_rng(0).random(2000)
    bs[:3] = [0.5, np.nextafter(0.5, 0), 0.5000001]
    acts = run_control(ctrl, bs)
    np.testing.assert_array_equal(acts, bs >= 0.5)
    assert ctrl.used == int((bs >= 0.5).sum())
    assert ctrl.current_lambda(123) == 0.5


def test_fixed_mode_respects_budget():
    ctrl = ControlTransfer("fixed", 0.5, 0.3, 0.03, 100, 20, budget=7)
    acts = run_control(ctrl, np.ones(50))
    assert acts.sum() == 7 and acts[:7].all() and not acts[7:].any()
    assert ctrl.used == 7


@pytest.mark.parametrize("rate,seed,dist", [(0.1, 0, "exp"), (0.05, 1, "exp"), (0.2, 2, "grow")])
def test_adaptive_mode_keeps_expert_share_near_target(rate, seed, dist):
    rng = np.random.default_rng(seed)
    n = 20000
    bs = rng.exponential(size=n)
    if dist == "grow":          # b drifts upward as Q grows: a past quantile lags behind
        bs = bs * (1 + np.arange(n) / 2000)
    ctrl = ControlTransfer("adaptive", 1.0, rate, rate, 0, 1000, budget=10**9)
    acts = run_control(ctrl, bs)
    assert acts.mean() <= rate + 0.02
    assert acts.mean() >= rate - 0.03
    for start in range(2000, n, 2000):           # also per window, not only on average
        assert acts[start:start + 2000].mean() <= rate + 0.02
    # the expert gets the high-b steps: λ is an upper quantile, not random gating
    assert np.median(bs[acts]) > np.median(bs[~acts])
    if dist == "exp":           # stationary b: λ tracks the (1 − rate) quantile of the recent window
        lam = ctrl.current_lambda(n)
        assert lam == pytest.approx(np.quantile(bs[-1000:], 1 - rate), rel=0.15)
        assert bs[1000:][acts[1000:]].min() >= np.quantile(bs, 1 - rate - 0.1)


def test_adaptive_mode_follows_decaying_schedule():
    rng = np.random.default_rng(3)
    ctrl = ControlTransfer("adaptive", 1.0, 0.3, 0.05, 10000, 1000, budget=10**9)
    assert ctrl.target_rate(0) == pytest.approx(0.3)
    assert ctrl.target_rate(5000) == pytest.approx(0.175)
    assert ctrl.target_rate(10000) == pytest.approx(0.05)
    assert ctrl.target_rate(99999) == pytest.approx(0.05)
    acts = run_control(ctrl, rng.exponential(size=20000))
    assert acts[1000:3000].mean() <= 0.3 + 0.02
    assert acts[1000:3000].mean() >= 0.2
    assert 0.03 <= acts[-5000:].mean() <= 0.05 + 0.02


def test_adaptive_mode_respects_budget():
    ctrl = ControlTransfer("adaptive", 1.0, 0.3, 0.3, 0, 200, budget=37)
    acts = run_control(ctrl, np.random.default_rng(4).random(5000))
    assert acts.sum() == 37 == ctrl.used
    assert not acts[np.nonzero(acts)[0][-1] + 1:].any()


def test_adaptive_zero_rate_never_asks():
    ctrl = ControlTransfer("adaptive", 1.0, 0.0, 0.0, 0, 50, budget=100)
    assert not run_control(ctrl, np.random.default_rng(5).random(500) * 100).any()


def test_expert_that_did_not_answer_does_not_use_budget():
    ctrl = ControlTransfer("fixed", 0.0, 0.3, 0.3, 0, 50, budget=3)
    for t in range(10):
        assert ctrl.expert_acts(1.0, t)
        ctrl.record_step(False)           # timed out: the agent acted
    assert ctrl.used == 0


def test_control_unknown_mode():
    with pytest.raises(ValueError):
        ControlTransfer("sometimes", 1.0, 0.3, 0.03, 10, 20, 10)


# =============================================================== (h) outbox


def outbox_row(i: int) -> Transition:
    return Transition(obs=np.full(OBS_DIM, i, np.float32), action=i % 4, reward=float(i),
                      next_obs=np.full(OBS_DIM, i + 1, np.float32), terminated=False, truncated=i % 5 == 4,
                      discount=0.99, b=0.1 * i, source=i % len(SOURCES), agent_action=(i + 1) % 4,
                      policy_version=i // 2, episode=i // 5)


def outbox_rows(outbox, k):
    """Feed ``k`` rows numbered i into the outbox, one step at a time."""
    for i in range(k):
        outbox.add([outbox_row(i)])


def test_outbox_splits_an_oversized_batch_into_full_chunks():
    sent = []
    ob = Outbox(actor_id=0, obs_dim=OBS_DIM, chunk_size=4, send=sent.append, resend_after_s=60.0)
    ob.add([outbox_row(i) for i in range(10)])
    assert [len(decode(p, TransitionChunk)) for p in sent] == [4, 4, 2]
    assert ob.transitions_sent == 10 and ob.rows == []


def test_outbox_chunks_with_increasing_seq_and_content():
    sent = []
    ob = Outbox(actor_id=4, obs_dim=OBS_DIM, chunk_size=4, send=sent.append, resend_after_s=60.0)
    outbox_rows(ob, 10)
    assert len(sent) == 2                      # two full chunks, two rows waiting
    ob.flush()
    ob.flush()                                 # nothing left: no empty chunk
    assert len(sent) == 3
    chunks = [decode(p, TransitionChunk) for p in sent]
    assert [c.seq for c in chunks] == [0, 1, 2]
    assert [len(c) for c in chunks] == [4, 4, 2]
    assert all(c.actor_id == 4 for c in chunks)
    reward = np.concatenate([c.reward for c in chunks])
    np.testing.assert_array_equal(reward, np.arange(10, dtype=np.float32))
    obs = np.concatenate([c.obs for c in chunks])
    np.testing.assert_array_equal(obs[:, 0], np.arange(10))
    source = np.concatenate([c.source for c in chunks])
    assert source.dtype == np.int8
    np.testing.assert_array_equal(source, np.arange(10) % len(SOURCES))
    assert ob.chunks_sent == 3 and ob.transitions_sent == 10
    assert set(ob.unacked) == {0, 1, 2}


def test_outbox_ack_and_resend_only_unacked_after_timeout():
    sent = []
    ob = Outbox(actor_id=1, obs_dim=OBS_DIM, chunk_size=2, send=sent.append, resend_after_s=0.15)
    outbox_rows(ob, 8)                         # seq 0..3
    first = list(sent)
    assert len(first) == 4
    ob.ack(2)
    assert set(ob.unacked) == {2, 3}
    ob.ack(1)                                  # acks only grow; an older one changes nothing
    assert set(ob.unacked) == {2, 3}
    sent.clear()
    ob.resend_due()
    assert sent == [] and ob.resent_chunks == 0   # not due yet
    time.sleep(0.2)
    ob.resend_due()
    assert sorted(decode(p, TransitionChunk).seq for p in sent) == [2, 3]
    assert sent == [first[2], first[3]] or sent == [first[3], first[2]]   # byte-identical resends
    assert ob.resent_chunks == 2
    sent.clear()
    ob.resend_due()
    assert sent == []                          # timer restarted by the resend
    ob.ack(4)
    assert ob.unacked == {}
    time.sleep(0.2)
    ob.resend_due()
    assert sent == [] and ob.resent_chunks == 2


def test_outbox_never_resends_before_timeout():
    sent = []
    ob = Outbox(actor_id=1, obs_dim=OBS_DIM, chunk_size=1, send=sent.append, resend_after_s=60.0)
    outbox_rows(ob, 3)
    for _ in range(5):
        ob.resend_due()
    assert len(sent) == 3 and ob.resent_chunks == 0


# =============================================================== (i) expert backends and dataset


class StepExpert:
    """An inner expert whose action encodes what it was shown: the request's step."""

    name = "step"

    def __init__(self, n_actions=1000):
        self.n = n_actions

    def act(self, request):
        return request.step % self.n


def request(step=0, episode=0, actor_id=0, n_actions=4, seed=None, agent_action=0, b=0.5):
    rng = np.random.default_rng(step if seed is None else seed)
    return InterventionRequest(actor_id=actor_id, episode=episode, step=step,
                               obs=rng.uniform(-1, 1, 8).astype(np.float32), agent_action=agent_action, b=b,
                               lam=0.25, held=False, n_actions=n_actions)


def test_noisy_expert_always_wrong_never_returns_inner_action():
    inner = StepExpert(4)
    noisy = NoisyExpert(inner, delay_steps=0, wrong_rate=1.0, seed=0)
    seen = {a: set() for a in range(4)}
    for step in range(400):
        req = request(step=step, n_actions=4)
        action = noisy.act(req)
        truth = inner.act(req)
        assert action != truth
        assert 0 <= action < 4
        seen[truth].add(action)
    assert all(seen[a] == set(range(4)) - {a} for a in range(4))   # every other action is used


def test_noisy_expert_clean_equals_heuristic():
    from types import SimpleNamespace

    from gymnasium.envs.box2d.lunar_lander import heuristic

    env = SimpleNamespace(unwrapped=SimpleNamespace(continuous=False))
    inner = HeuristicExpert("LunarLander-v3")
    noisy = NoisyExpert(inner, delay_steps=0, wrong_rate=0.0, seed=0)
    actions = set()
    for step in range(300):
        req = request(step=step, episode=step // 50)
        want = int(heuristic(env, req.obs))
        assert inner.act(req) == want
        assert noisy.act(req) == want
        actions.add(want)
    assert len(actions) > 1        # the states were varied enough to make the check meaningful


def test_noisy_expert_reaction_delay():
    noisy = NoisyExpert(StepExpert(), delay_steps=2, wrong_rate=0.0, seed=0)
    answers = [noisy.act(request(step=s, episode=0)) for s in range(6)]
    assert answers == [0, 0, 0, 1, 2, 3]       # the oldest state seen within the last 2 steps
    assert noisy.act(request(step=0, episode=1)) == 0    # a new episode forgets the old states
    assert noisy.act(request(step=10, episode=1)) == 10  # nothing seen within the window: answer now
    assert noisy.act(request(step=3, episode=0, actor_id=1)) == 3   # per actor


def test_answer_recorder_and_load_dataset_round_trip(tmp_path):
    reqs = [request(step=s, episode=s // 2, actor_id=s % 2, agent_action=s % 4, b=0.25 * s + 0.1) for s in range(5)]
    answers = [3, 1, 0, 2, 2]
    times = [1000.5 + s for s in range(5)]
    intervened = [True, False, True, True, False]
    sources = ["human", "human", "heuristic", "noisy", "human"]
    rec = AnswerRecorder(tmp_path / "expert" / "e0.msgpack")
    for r, a, i, t, src in zip(reqs, answers, intervened, times, sources):
        rec.record(r, Answer(a, i, src, latency_s=t - 1000), t)
    rec.close()
    ds = load_dataset(tmp_path / "expert" / "e0.msgpack")
    assert len(ds) == 5
    np.testing.assert_array_equal(ds.actor_id, [r.actor_id for r in reqs])
    np.testing.assert_array_equal(ds.episode, [r.episode for r in reqs])
    np.testing.assert_array_equal(ds.step, [r.step for r in reqs])
    np.testing.assert_array_equal(ds.agent_action, [r.agent_action for r in reqs])
    np.testing.assert_array_equal(ds.action, answers)
    np.testing.assert_array_equal(ds.intervene, intervened)
    np.testing.assert_array_equal(ds.b, np.array([r.b for r in reqs], np.float32))
    np.testing.assert_array_equal(ds.wall_time, times)
    np.testing.assert_array_equal(ds.source, sources)
    np.testing.assert_array_equal(ds.latency_s, [t - 1000 for t in times])
    assert ds.obs.dtype == np.float32 and ds.obs.shape == (5, 8)
    np.testing.assert_array_equal(ds.obs, np.stack([r.obs for r in reqs]))

    # a directory: every *.msgpack file, appended to across recorder instances
    rec2 = AnswerRecorder(tmp_path / "expert" / "e1.msgpack")
    rec2.record(reqs[0], Answer(1, True, "heuristic"), 2000.0)
    rec2.close()
    rec3 = AnswerRecorder(tmp_path / "expert" / "e1.msgpack")
    rec3.record(reqs[1], Answer(0, True, "heuristic"), 2001.0)
    rec3.close()
    both = load_dataset(tmp_path / "expert")
    assert len(both) == 7
    np.testing.assert_array_equal(both.action, answers + [1, 0])


def test_load_dataset_empty_directory(tmp_path):
    ds = load_dataset(tmp_path)
    assert len(ds) == 0


def test_eq5s_sum_of_inverse_b_never_goes_below_zero_as_rows_are_overwritten():
    """Σ b⁻¹ is kept by additions and subtractions of terms up to 1e8: round-off must not leave it negative
    (weights divided by a negative sum would flip sign) once only small terms, or none, remain."""
    w = Eq5Weighting()
    rows = [np.array([1.633548572701849, 1e-8, 2e-8]), np.full(3, 0.07683529485787406)]   # left -3.8e-9 unclamped
    agent = np.zeros(3, bool)
    for b in rows:
        w.insert(b, agent)
    for b in rows:
        w.remove(b, agent)
    assert w.n_m == 0 and w.machine_sum >= 0.0
