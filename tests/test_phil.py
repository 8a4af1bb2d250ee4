"""The PHIL baseline's parts against hand-computed values (priorities, margin loss, sum tree, takeover rule),
and the margin term every method with an expert trains with."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from expert_service.backends import takes_over
from expert_service.lunar_lander import in_danger
from learner.ddqn import DDQN, large_margin_loss
from learner.replay import Batch
from learner.sampling import PrioritizedSampler, SumTree, phil_priority
from protocol.messages import SOURCES, InterventionRequest


def test_phil_priority_adds_the_exponentiated_advantage_on_expert_rows():
    td = np.array([0.5, 2.0, 0.0, 1.0])
    adv = np.array([1.0, -0.5, 10.0, 3.0])
    expert = np.array([True, True, True, False])
    got = phil_priority(td, adv, expert, clip=5.0)
    np.testing.assert_allclose(got, [0.5 + math.e, 2.0 + math.exp(-0.5), math.exp(5.0), 1.0])


def test_large_margin_loss_by_hand():
    q = torch.tensor([[1.0, 2.0, 0.5], [3.0, 1.0, 2.9]])
    expert = torch.tensor([0, 0])
    # row 0: max(1+0, 2+0.8, 0.5+0.8) - 1 = 1.8 ; row 1: max(3, 1.8, 3.7) - 3 = 0.7
    np.testing.assert_allclose(large_margin_loss(q, expert, 0.8).numpy(), [1.8, 0.7], rtol=1e-6)
    # expert action already ahead by more than the margin: no loss
    assert large_margin_loss(torch.tensor([[5.0, 1.0, 0.0]]), torch.tensor([0]), 0.8).item() == 0.0


def test_sum_tree_sums_and_finds():
    tree = SumTree(5)
    tree.set(np.array([0, 1, 2, 3, 4]), np.array([1.0, 2.0, 3.0, 4.0, 0.0]))
    assert tree.total == 10.0
    np.testing.assert_array_equal(tree.find(np.array([0.0, 0.99, 1.0, 2.99, 3.0, 6.0, 9.99])), [0, 0, 1, 1, 2, 3, 3])
    tree.set(np.array([1, 1]), np.array([5.0, 0.5]))
    assert tree.total == pytest.approx(8.5)
    np.testing.assert_array_equal(tree.get(np.array([1])), [0.5])


def test_prioritized_sampler_draws_in_proportion_and_weights_by_importance():
    sampler = PrioritizedSampler(4, alpha=1.0, beta=1.0, beta_steps=0, eps=1e-9, adv_clip=5.0)
    sampler.on_write(np.arange(4), np.zeros(4, bool))
    sampler.prioritize(np.arange(4), np.array([1.0, 1.0, 2.0, 4.0]))
    rng = np.random.default_rng(0)
    counts = np.zeros(4)
    for _ in range(500):
        idx, weight = sampler.sample(4, 16, rng, step=0)
        np.add.at(counts, idx, 1)
    np.testing.assert_allclose(counts / counts.sum(), [0.125, 0.125, 0.25, 0.5], atol=0.02)
    idx, weight = sampler.sample(4, 64, rng, step=0)
    # w ∝ (N·P)^-1: the rarest entries get weight 1, the most likely 1/4
    expected = {0: 1.0, 1: 1.0, 2: 0.5, 3: 0.25}
    np.testing.assert_allclose(weight, [expected[i] for i in idx], rtol=1e-6)
    sampler.on_write(np.array([0]), np.zeros(1, bool))
    assert sampler.tree.get(np.array([0]))[0] == pytest.approx(4.0)   # new entries get the max priority


def request(obs, agent_action, kind):
    return InterventionRequest(actor_id=0, episode=0, step=0, obs=np.asarray(obs, np.float32),
                               agent_action=agent_action, b=0.0, lam=1.0, held=False, n_actions=4, kind=kind)


def test_expert_takes_over_on_watch_only_when_it_disagrees_in_danger():
    calm = [0.0, 1.0, 0.0, -0.1, 0.0, 0.0, 0.0, 0.0]
    tilted = [0.0, 1.0, 0.0, -0.1, 0.3, 0.0, 0.0, 0.0]
    falling_low = [0.0, 0.3, 0.0, -0.5, 0.0, 0.0, 0.0, 0.0]
    assert not in_danger(np.array(calm)) and in_danger(np.array(tilted))
    assert in_danger(np.array(falling_low))
    assert takes_over(request(calm, 1, "takeover"), expert_action=1)
    assert not takes_over(request(calm, 1, "watch"), expert_action=2)
    assert not takes_over(request(tilted, 2, "watch"), expert_action=2)
    assert takes_over(request(tilted, 1, "watch"), expert_action=2)


def _expert_batch(rows: int, expert_action: int, expert: bool, rng: np.random.Generator) -> Batch:
    obs = rng.normal(size=(rows, 8)).astype(np.float32)
    source = SOURCES.index("heuristic" if expert else "agent")
    return Batch(obs=obs, action=np.full(rows, expert_action), reward=np.zeros(rows, np.float32), next_obs=obs,
                 terminated=np.ones(rows, bool), truncated=np.zeros(rows, bool), discount=np.ones(rows, np.float32),
                 b=np.zeros(rows, np.float32), source=np.full(rows, source, np.int8),
                 agent_action=np.zeros(rows, np.int64), policy_version=np.zeros(rows, np.int64),
                 episode=np.zeros(rows, np.int64), expert=np.full(rows, expert), weight=np.ones(rows, np.float32),
                 index=np.arange(rows))


@pytest.mark.parametrize("expert", [True, False])
def test_margin_term_makes_the_expert_action_greedy_on_expert_rows_only(expert):
    rng = np.random.default_rng(0)
    batch = _expert_batch(32, expert_action=2, expert=expert, rng=rng)
    ddqn = DDQN(8, 4, [32, 32], 0.0, 1e-2, "huber", 10.0, 1_000, seed=0, margin=0.8, margin_weight=1.0)
    for _ in range(300):
        stats = ddqn.update(batch).stats
    with torch.no_grad():
        q = ddqn.online(torch.from_numpy(batch.obs))
    assert ("margin_loss" in stats) is expert
    gap = q[:, 2] - torch.cat([q[:, :2], q[:, 3:]], dim=1).max(dim=1).values
    if expert:
        assert (gap >= 0.7).all(), "the margin loss lifts the expert action at least ~0.8 above the rest"
    else:
        assert (gap < 0.7).any(), "machine rows learn from TD alone; no margin is imposed"
