"""The hand-written updates (learner.ddqn.DDQN, learner.imitation.ImitationPolicy) compute their autograd
references' updates."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from learner.ddqn import DDQN, ReferenceDDQN, churn_loss, q_filter_pass
from learner.durable import read_checkpoint, write_checkpoint
from learner.fastnet import DropoutMasks
from learner.imitation import ImitationPolicy, ReferenceImitation
from learner.replay import Batch
from learner.threads import learner_threads
from protocol.config import ConfigError, load_config

OBS, ACTIONS, HIDDEN, DROPOUT = 8, 4, [32, 24], 0.2


def make_batch(rng: np.random.Generator, rows: int, expert_share: float, reference: bool = False) -> Batch:
    """A random batch; with ``reference`` also ``rows`` reference observations (the churn term's)."""
    def normal(*shape: int) -> np.ndarray:
        return rng.normal(size=shape).astype(np.float32)

    expert = rng.random(rows) < expert_share
    batch = Batch(obs=normal(rows, OBS), action=rng.integers(0, ACTIONS, rows), reward=5 * normal(rows),
                  next_obs=normal(rows, OBS), terminated=rng.random(rows) < 0.2, truncated=np.zeros(rows, bool),
                  discount=np.full(rows, 0.97, np.float32), b=np.abs(normal(rows)),
                  source=2 * expert.astype(np.int8), agent_action=rng.integers(0, ACTIONS, rows),
                  policy_version=np.zeros(rows, np.int64), episode=np.zeros(rows, np.int64), expert=expert,
                  weight=(0.2 + rng.random(rows)).astype(np.float32), index=np.arange(rows))
    if reference:
        batch.reference_obs = normal(rows, OBS)
    return batch


FILTERS = [(False, 0.8), (True, 0.05)]
"""(q_filter, filter_tolerance): the term on every expert row, and on those the Q-filter passes (0.05: on
these small random Q-values some rows fail)."""


OPTIONS = {"hard_target": {}, "soft_target": {"target_tau": 0.3}, "churn": {"churn_weight": 0.5},
           "soft_target_and_churn": {"target_tau": 0.05, "churn_weight": 2.0}}
"""The target network's schedule and CHAIN's churn term (``learner.target_tau``, ``learner.churn_weight``)."""


def pair(loss: str, grad_clip: float, seed: int = 3, q_filter: bool = False, tolerance: float = 0.8,
         layer_norm: bool = False, target_tau: float = 0.0, churn_weight: float = 0.0) -> tuple[DDQN, ReferenceDDQN]:
    args = (OBS, ACTIONS, HIDDEN, DROPOUT, 1e-2, loss, grad_clip, 5, seed)
    kwargs = dict(margin=0.8, margin_weight=0.7, lr_end=2e-3, lr_decay_updates=12, q_filter=q_filter,
                  filter_tolerance=tolerance, layer_norm=layer_norm, target_tau=target_tau, churn_weight=churn_weight)
    fast = DDQN(*args, **kwargs)
    reference = ReferenceDDQN(*args, masks=DropoutMasks(DROPOUT, HIDDEN, seed), **kwargs)
    return fast, reference


def flat(values) -> np.ndarray:
    return np.concatenate([v.detach().reshape(-1).numpy() for v in values])


LAYER_NORM = pytest.mark.parametrize("layer_norm", [False, True], ids=["plain", "layer_norm"])
EACH_OPTION = pytest.mark.parametrize("options", OPTIONS.values(), ids=OPTIONS.keys())


@LAYER_NORM
@pytest.mark.parametrize("q_filter,tolerance", FILTERS)
@pytest.mark.parametrize("loss", ["huber", "mse"])
@EACH_OPTION
def test_twenty_updates_equal_the_reference(loss: str, q_filter: bool, tolerance: float, layer_norm: bool,
                                            options: dict) -> None:
    grad_clip = 0.1
    fast, reference = pair(loss, grad_clip, q_filter=q_filter, tolerance=tolerance, layer_norm=layer_norm, **options)
    churn = "churn_weight" in options
    rng = np.random.default_rng(11)
    clipped, partly_passed = 0, 0
    for step in range(20):
        batch = make_batch(rng, 32 if step % 3 == 1 else 64, expert_share=0.0 if step % 7 == 3 else 0.3,
                           reference=churn)
        got, want = fast.update(batch), reference.update(batch)
        clipped += bool(np.isclose(float(torch.linalg.vector_norm(fast.flat.optimizer.grad)), grad_clip, rtol=1e-4))
        assert got.stats.keys() == want.stats.keys()
        assert ("margin_loss" in got.stats) == ("expert_pass" in got.stats) == bool(batch.expert.any())
        assert ("churn_loss" in got.stats) is churn
        if churn and step:
            assert got.stats["churn_loss"] > 0
        partly_passed += 0 < got.stats.get("expert_pass", 0) < 1
        for key, value in want.stats.items():
            assert got.stats[key] == pytest.approx(value, rel=1e-4, abs=1e-5), (step, key)
        np.testing.assert_allclose(got.td_abs, want.td_abs, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(got.advantage, want.advantage, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(flat(fast.online.parameters()), flat(reference.online.parameters()),
                                   rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(flat(fast.target.parameters()), flat(reference.target.parameters()),
                                   rtol=1e-4, atol=1e-6)
    assert fast.updates == reference.updates == 20
    assert fast.learning_rate() == reference.learning_rate() == pytest.approx(2e-3)
    assert clipped >= 10
    if q_filter:
        assert partly_passed >= 5
    assert not np.allclose(flat(fast.target.parameters()),
                           flat(pair(loss, grad_clip, layer_norm=layer_norm)[0].target.parameters()))
    for got, want in zip(fast.online.export(), reference.online.export()):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)


@LAYER_NORM
@pytest.mark.parametrize("q_filter,tolerance", FILTERS)
@pytest.mark.parametrize("loss", ["huber", "mse"])
@pytest.mark.parametrize("churn_weight", [0.0, 30.0], ids=["td", "td_and_churn"])
def test_hand_written_gradient_equals_autograd(loss: str, q_filter: bool, tolerance: float, layer_norm: bool,
                                               churn_weight: float) -> None:
    fast, reference = pair(loss, grad_clip=1e6, q_filter=q_filter, tolerance=tolerance, layer_norm=layer_norm,
                           churn_weight=churn_weight)
    rng = np.random.default_rng(5)
    for _ in range(7):
        batch = make_batch(rng, 48, expert_share=0.4, reference=True)
        fast.update(batch)
        reference.update(batch)
    batch = make_batch(rng, 48, expert_share=0.4, reference=True)
    stats, _, _, _ = fast.gradient(batch)
    value, want_stats, _, _, _ = reference.loss(batch)
    reference.online.zero_grad(set_to_none=True)
    value.backward()
    want = flat(p.grad for p in reference.online.parameters())
    assert stats == pytest.approx(want_stats, rel=1e-5)
    assert np.abs(want).max() > 1e-2
    if churn_weight:
        reference_obs = torch.from_numpy(batch.reference_obs)
        term = churn_weight * churn_loss(reference.online.eval()(reference_obs), reference.previous(reference_obs).detach())
        alone = flat(torch.autograd.grad(term, list(reference.online.parameters())))
        assert np.linalg.norm(alone) > 0.1 * np.linalg.norm(want)
    np.testing.assert_allclose(fast.flat.layout.canonical(fast.flat.optimizer.grad).numpy(), want, rtol=1e-4, atol=1e-6)
    norms = [m for m in reference.online.body if isinstance(m, torch.nn.LayerNorm)]
    assert len(norms) == (len(HIDDEN) if layer_norm else 0)
    for norm, block in zip(norms, fast.flat.layout.norms(fast.flat.optimizer.grad)):
        assert norm.weight.grad.abs().max() > 1e-3 and norm.bias.grad.abs().max() > 1e-3
        np.testing.assert_allclose(block.numpy(), torch.stack([norm.weight.grad, norm.bias.grad]).numpy(),
                                   rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("tau", [0.25, 1.0])
def test_a_soft_target_moves_tau_of_the_way_to_the_online_network_after_every_update(tau: float) -> None:
    """θ⁻ ← (1 − τ)·θ⁻ + τ·θ after each update, past ``target_update_every`` (5) too: no hard copy then."""
    fast, reference = pair("huber", grad_clip=1.0, target_tau=tau)
    rng = np.random.default_rng(12)
    for step in range(12):
        batch = make_batch(rng, 32, expert_share=0.3)
        for net in (fast, reference):
            before = flat(net.target.parameters())
            net.update(batch)
            online, target = flat(net.online.parameters()), flat(net.target.parameters())
            np.testing.assert_allclose(target, (1 - tau) * before + tau * online, rtol=1e-6, atol=1e-7)
            assert np.allclose(target, online, rtol=0, atol=1e-7) is (tau == 1.0), step
    np.testing.assert_allclose(flat(fast.target.parameters()), flat(reference.target.parameters()), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_churn_term_holds_the_reference_rows_q_values_closer_in_one_update(seed: int) -> None:
    """From one state (θ, θ_prev, Adam's moments, the masks' generator), one update on one batch with the
    churn term moves Q(s, ·) on its reference rows less than without it, both from θ and from θ_prev."""
    churned, _ = pair("huber", grad_clip=10.0, seed=seed, churn_weight=10.0)
    rng = np.random.default_rng(seed)
    for _ in range(6):
        churned.update(make_batch(rng, 64, expert_share=0.3, reference=True))
    plain, _ = pair("huber", grad_clip=10.0, seed=seed)
    plain.load_state_dict(churned.state_dict())
    batch = make_batch(rng, 64, expert_share=0.3, reference=True)
    reference_obs = torch.from_numpy(batch.reference_obs)
    previous = churned.fast_previous.q_values(reference_obs).numpy().copy()
    now = churned.flat.net.q_values(reference_obs).numpy().copy()
    assert not np.allclose(previous, now)
    moved = {}
    for name, net in (("churned", churned), ("plain", plain)):
        np.testing.assert_array_equal(net.flat.net.q_values(reference_obs).numpy(), now)
        net.update(batch)
        after = net.flat.net.q_values(reference_obs).numpy()
        moved[name] = (np.abs(after - now).mean(), np.abs(after - previous).mean())
    assert moved["churned"][0] < moved["plain"][0]
    assert moved["churned"][1] < moved["plain"][1]
    assert moved["churned"][0] > 0


@pytest.mark.parametrize("loss", ["huber", "mse"])
def test_the_q_filter_drops_the_imitation_term_exactly_on_the_rows_it_fails(loss: str) -> None:
    """With the filter, the gradient is that of the unfiltered update on a batch whose only expert rows are
    those where Q(s, a_E) ≥ max_a Q(s, a) − τ under the update's own dropout masks."""
    tolerance = 0.05
    filtered, reference = pair(loss, grad_clip=1e6, q_filter=True, tolerance=tolerance)
    unfiltered, _ = pair(loss, grad_clip=1e6)
    batch = make_batch(np.random.default_rng(4), 64, expert_share=0.6)
    _, _, _, q, q_all = reference.loss(batch)
    passed = batch.expert & q_filter_pass(q_all.detach().numpy(), q.detach().numpy(), tolerance)
    assert 0 < passed.sum() < batch.expert.sum()
    stats, _, _, _ = filtered.gradient(batch)
    assert stats["expert_pass"] == pytest.approx(passed.sum() / batch.expert.sum())
    want_stats, _, _, _ = unfiltered.gradient(dataclasses.replace(batch, expert=passed))
    assert stats["margin_loss"] == pytest.approx(want_stats["margin_loss"], rel=1e-5)
    np.testing.assert_allclose(filtered.flat.optimizer.grad.numpy(), unfiltered.flat.optimizer.grad.numpy(), rtol=1e-5, atol=1e-7)
    unfiltered_all, _ = pair(loss, grad_clip=1e6)
    unfiltered_all.gradient(batch)
    assert not np.allclose(unfiltered_all.flat.optimizer.grad.numpy(), filtered.flat.optimizer.grad.numpy(), atol=1e-5)


def test_the_q_filter_passes_the_expert_within_the_tolerance_of_the_best_action() -> None:
    q_all = np.array([[1.0, 2.0, 0.5], [3.0, 1.0, 2.9], [0.0, 0.0, 0.0]], np.float32)
    q_expert = q_all[[0, 1, 2], [0, 2, 1]]
    np.testing.assert_array_equal(q_filter_pass(q_all, q_expert, 0.5), [False, True, True])
    np.testing.assert_array_equal(q_filter_pass(q_all, q_expert, 1.0), [True, True, True])
    np.testing.assert_array_equal(q_filter_pass(q_all, q_expert, 0.0), [False, False, True])


def test_masks_keep_units_at_the_dropout_rate_and_average_one() -> None:
    masks = DropoutMasks(0.1, [256, 128], seed=0)
    keep_probability = masks.threshold / 2**16
    assert abs(keep_probability - 0.9) <= 2**-17
    assert keep_probability * masks.scale == pytest.approx(1.0, rel=1e-15)
    draws = [np.concatenate([m.numpy().ravel() for m in masks.draw(100)]) for _ in range(20)]
    kept = np.mean(draws)
    assert abs(kept - keep_probability) < 4 * np.sqrt(0.09 / (20 * 100 * 384))
    assert not np.array_equal(draws[0], draws[1])
    assert [m.shape for m in masks.draw(100)] == [(100, 256), (100, 128)]



def test_learner_takes_a_second_thread_only_where_a_whole_core_is_idle() -> None:
    assert learner_threads(0, actors=1, cores=4, busy=0.0)[0] == 2
    assert learner_threads(0, actors=1, cores=4, busy=2.0)[0] == 1
    assert learner_threads(0, actors=1, cores=2, busy=0.0)[0] == 1
    assert learner_threads(0, actors=1, cores=1, busy=0.0)[0] == 1
    assert learner_threads(0, actors=8, cores=4, busy=0.0)[0] == 1
    assert learner_threads(0, actors=8, cores=64, busy=3.0)[0] == 2
    threads, why = learner_threads(3, actors=8, cores=2, busy=5.0)
    assert threads == 3 and "learner.threads = 3" in why
    assert "4 usable cores, load 0.50" in learner_threads(0, actors=1, cores=4, busy=0.5)[1]
    assert learner_threads(0, actors=1)[0] in (1, 2)
    with pytest.raises(ConfigError, match="learner.threads = -1"):
        load_config(overrides=["learner.threads=-1"])


@LAYER_NORM
@EACH_OPTION
def test_a_checkpoint_restores_the_update_state(tmp_path, layer_norm: bool, options: dict) -> None:
    fast, _ = pair("huber", grad_clip=1.0, layer_norm=layer_norm, **options)
    churn = "churn_weight" in options
    rng = np.random.default_rng(8)
    for _ in range(6):
        fast.update(make_batch(rng, 32, expert_share=0.3, reference=churn))
    write_checkpoint(tmp_path / "latest.ckpt", fast.state_dict())
    restored, _ = pair("huber", grad_clip=1.0, seed=9, layer_norm=layer_norm, **options)
    restored.load_state_dict(read_checkpoint(tmp_path / "latest.ckpt"))
    assert restored.updates == 6
    np.testing.assert_array_equal(restored.flat.params.numpy(), fast.flat.params.numpy())
    np.testing.assert_array_equal(restored.target_flat.numpy(), fast.target_flat.numpy())
    if churn:
        assert not np.array_equal(fast.previous_flat.numpy(), fast.flat.params.numpy())
        np.testing.assert_array_equal(restored.previous_flat.numpy(), fast.previous_flat.numpy())
    for key in ("exp_avg", "exp_avg_sq", "step"):
        np.testing.assert_array_equal(restored.flat.optimizer.state_dict()[key].numpy(),
                                      fast.flat.optimizer.state_dict()[key].numpy())
    for got, want in zip(restored.online.export(), fast.online.export(), strict=True):
        np.testing.assert_array_equal(got, want)
    batch = make_batch(rng, 32, expert_share=0.3, reference=churn)
    before = restored.online.export()
    assert restored.update(batch).stats == fast.update(batch).stats
    assert not np.array_equal(before[0], restored.online.export()[0])
    np.testing.assert_array_equal(restored.flat.params.numpy(), fast.flat.params.numpy())
    np.testing.assert_array_equal(restored.target_flat.numpy(), fast.target_flat.numpy())
    if layer_norm:
        assert not np.array_equal(before[2], restored.online.export()[2])
        other, _ = pair("huber", grad_clip=1.0, layer_norm=False)
        with pytest.raises(RuntimeError, match="body.1.weight"):
            other.load_state_dict(read_checkpoint(tmp_path / "latest.ckpt"))


@LAYER_NORM
def test_block_layout_keeps_the_modules_parameters_and_a_canonical_order(layer_norm: bool) -> None:
    fast, _ = pair("huber", grad_clip=1.0, layer_norm=layer_norm)
    layout = fast.flat.layout
    np.testing.assert_array_equal(layout.canonical(layout.params).numpy(), flat(fast.online.parameters()))
    for block, module in zip(layout.blocks(layout.params), [m for m in fast.online.body if isinstance(m, torch.nn.Linear)]):
        assert block.shape == (module.in_features + 1, module.out_features)
        assert module.weight.data_ptr() == block.data_ptr() and module.bias.data_ptr() == block[-1].data_ptr()
    norms = [m for m in fast.online.body if isinstance(m, torch.nn.LayerNorm)]
    assert len(norms) == len(layout.norms(layout.params)) == (len(HIDDEN) if layer_norm else 0)
    for block, module in zip(layout.norms(layout.params), norms):
        assert block.shape == (2, module.weight.numel())
        assert module.weight.data_ptr() == block.data_ptr() and module.bias.data_ptr() == block[1].data_ptr()
    scratch = torch.zeros_like(layout.params)
    layout.load_canonical(scratch, layout.canonical(layout.params))
    np.testing.assert_array_equal(scratch.numpy(), layout.params.numpy())
    layout.params.mul_(2.0)
    np.testing.assert_allclose(fast.online.export()[0], 2.0 * layout.blocks(scratch)[0][:-1].numpy())


def imitation_pair(grad_clip: float, seed: int = 3, layer_norm: bool = False) -> tuple[ImitationPolicy, ReferenceImitation]:
    args = (OBS, ACTIONS, HIDDEN, DROPOUT, 1e-2, grad_clip, seed, 2e-3, 12, layer_norm)
    return ImitationPolicy(*args), ReferenceImitation(*args, masks=DropoutMasks(DROPOUT, HIDDEN, seed))


def imitation_batch(rng: np.random.Generator, step: int) -> Batch:
    """Every kind of batch the learner gives it: all rows the expert's (its sampler's), some, none."""
    share = (1.0, 0.4, 0.0, 1.0, 0.1)[step % 5]
    batch = make_batch(rng, 32 if step % 3 == 1 else 64, expert_share=share)
    batch.obs *= 3.0
    return batch


@LAYER_NORM
def test_twenty_imitation_updates_equal_the_reference(layer_norm: bool) -> None:
    grad_clip = 0.5
    fast, reference = imitation_pair(grad_clip, layer_norm=layer_norm)
    rng = np.random.default_rng(21)
    clipped = skipped = 0
    for step in range(20):
        batch = imitation_batch(rng, step)
        before = flat(fast.online.parameters())
        got, want = fast.update(batch), reference.update(batch)
        assert got.stats.keys() == want.stats.keys()
        for key, value in want.stats.items():
            assert got.stats[key] == pytest.approx(value, rel=1e-5, abs=1e-6), (step, key)
        if batch.expert.any():
            clipped += bool(np.isclose(float(torch.linalg.vector_norm(fast.flat.optimizer.grad)), grad_clip, rtol=1e-4))
            assert got.stats["imitation_rows"] == batch.expert.sum() and 0 <= got.stats["accuracy"] <= 1
        else:
            skipped += 1
            assert got.stats == {"imitation_rows": 0.0}
            np.testing.assert_array_equal(flat(fast.online.parameters()), before)
        np.testing.assert_allclose(flat(fast.online.parameters()), flat(reference.online.parameters()),
                                   rtol=1e-4, atol=1e-6)
    assert fast.updates == reference.updates == 20 and skipped == 4
    assert fast.learning_rate() == reference.learning_rate() == pytest.approx(2e-3)
    assert clipped >= 5
    assert not np.allclose(flat(fast.online.parameters()),
                           flat(imitation_pair(grad_clip, layer_norm=layer_norm)[0].online.parameters()))
    for got, want in zip(fast.online.export(), reference.online.export()):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)


@LAYER_NORM
@pytest.mark.parametrize("share", [1.0, 0.3])
def test_hand_written_imitation_gradient_equals_autograd(share: float, layer_norm: bool) -> None:
    fast, reference = imitation_pair(grad_clip=1e6, layer_norm=layer_norm)
    rng = np.random.default_rng(6)
    for step in range(6):
        batch = imitation_batch(rng, step)
        fast.update(batch)
        reference.update(batch)
    batch = make_batch(rng, 48, expert_share=share)
    stats = fast.gradient(batch)
    value, logits, target = reference.loss(batch)
    reference.online.zero_grad(set_to_none=True)
    value.backward()
    want = flat(p.grad for p in reference.online.parameters())
    assert stats["loss"] == pytest.approx(float(value.detach()), rel=1e-5)
    assert stats["accuracy"] == pytest.approx(float((logits.argmax(dim=1) == target).float().mean()))
    assert np.abs(want).max() > 1e-2
    np.testing.assert_allclose(fast.flat.layout.canonical(fast.flat.optimizer.grad).numpy(), want, rtol=1e-4, atol=1e-6)


def test_a_checkpoint_restores_the_imitation_update_state(tmp_path) -> None:
    fast, _ = imitation_pair(grad_clip=1.0)
    rng = np.random.default_rng(9)
    for step in range(6):
        fast.update(imitation_batch(rng, step))
    write_checkpoint(tmp_path / "latest.ckpt", fast.state_dict())
    restored, _ = imitation_pair(grad_clip=1.0, seed=10)
    restored.load_state_dict(read_checkpoint(tmp_path / "latest.ckpt"))
    assert restored.updates == 6
    np.testing.assert_array_equal(restored.flat.params.numpy(), fast.flat.params.numpy())
    for key in ("exp_avg", "exp_avg_sq", "step"):
        np.testing.assert_array_equal(restored.flat.optimizer.state_dict()[key].numpy(),
                                      fast.flat.optimizer.state_dict()[key].numpy())
    for step in range(6, 9):
        batch = imitation_batch(rng, step)
        assert restored.update(batch).stats == fast.update(batch).stats
        np.testing.assert_array_equal(restored.flat.params.numpy(), fast.flat.params.numpy())
    assert restored.learning_rate() == fast.learning_rate()
