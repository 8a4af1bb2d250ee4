"""Several envs per actor process: the batched MC-dropout pass, the lanes' scheduling by credit, each lane's
share of the budgets and its seeds, and the ``actor.envs`` setting."""

from __future__ import annotations

import numpy as np
import pytest
from test_cores import Expert, actor_config, weights
from test_math import mc_q_values, torch_net

from actors.core import ActorCore
from actors.lanes import Lane, budget_steps, step_ready
from actors.outbox import Outbox
from actors.policy import NumpyQNetwork
from protocol.codec import decode
from protocol.config import ConfigError, load_config
from protocol.envs import make_env
from protocol.messages import TransitionChunk


@pytest.mark.parametrize("hidden", [[32, 16], [15]], ids=["even", "odd-widths"])
def test_the_batched_pass_equals_one_pass_per_observation_on_the_same_rng_stream(hidden):
    net = NumpyQNetwork(torch_net(8, 4, hidden, 0.3, seed=2).export(), 0.3)
    obs = np.random.default_rng(5).normal(size=(7, 8)).astype(np.float32)
    q_det, q_mc = net.mc_q_values_batch(obs, 10, np.random.default_rng(11))
    assert q_det.shape == (7, 4) and q_mc.shape == (7, 10, 4)
    one_by_one = np.random.default_rng(11)
    for i in range(7):
        det, mc = mc_q_values(net, obs[i], 10, one_by_one)
        np.testing.assert_allclose(q_det[i], det, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(q_mc[i], mc, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(q_det, net.q_values(obs), rtol=1e-5, atol=1e-6)
    assert len({q_mc[i, 0, 0] for i in range(7)}) == 7
    assert not np.allclose(q_mc[0], q_mc[0, :1])              # the passes differ within an observation


def lanes(cfg, n: int, sent: dict[int, list[bytes]]) -> list[Lane]:
    """``n`` lanes of process 0 on LunarLander, sharing one policy, their chunks collected in ``sent``."""
    policy = NumpyQNetwork(weights(8, 4).params, cfg.network.dropout)
    out = []
    for actor_id in cfg.lane_ids(0):
        core = ActorCore(cfg, actor_id, 8, 4, Expert() if cfg.method.uses_expert else None)
        core.set_policy(policy, 3)
        sent[actor_id] = []
        outbox = Outbox(actor_id, 8, cfg.transport.chunk_size, sent[actor_id].append, 60.0, None,
                        lambda payload: None)
        lane = Lane(cfg, core, make_env(cfg.run.env_id), outbox)
        lane.start()
        out.append(lane)
    assert len(out) == n
    return out


def test_a_lane_without_credit_is_skipped_and_the_others_step_on():
    cfg = actor_config("ddqn", "actor.envs=3", "run.steps=300", "transport.chunk_size=8")
    sent: dict[int, list[bytes]] = {}
    a, b, c = lanes(cfg, 3, sent)
    credit = {0: 0, 1: 20, 2: 5}
    may_step = lambda lane: credit[lane.actor_id] > lane.core.steps  # noqa: E731
    stepped = [step_ready([a, b, c], np.random.default_rng(0), may_step) for _ in range(20)]
    assert [len(s) for s in stepped] == [2] * 5 + [1] * 15
    assert (a.core.steps, b.core.steps, c.core.steps) == (0, 20, 5)
    assert step_ready([a, b, c], np.random.default_rng(0), may_step) == []   # now the process waits
    credit[0] = 4
    assert [lane.actor_id for lane in step_ready([a, b, c], np.random.default_rng(0), may_step)] == [0]
    a.finish(episode_over=True)
    b.finish(episode_over=True)
    for lane, steps in ((a, 1), (b, 20)):
        chunks = [decode(p, TransitionChunk) for p in sent[lane.actor_id]]
        assert {ch.actor_id for ch in chunks} == {lane.actor_id} and [ch.seq for ch in chunks] == list(range(len(chunks)))
        assert sum(len(ch) for ch in chunks) == steps
        assert {int(v) for ch in chunks for v in ch.policy_version} == {3}


def test_a_lane_stops_at_its_share_of_the_run_and_the_shares_add_up():
    cfg = actor_config("ddqn", "actor.envs=3", "run.actors=2", "run.steps=1001")
    assert cfg.logical_actors == 6 and list(cfg.lane_ids(1)) == [3, 4, 5]
    shares = [budget_steps(cfg, i) for i in range(6)]
    assert sum(shares) == 1001 and max(shares) - min(shares) <= 1
    small = actor_config("ddqn", "actor.envs=2", "run.steps=7")
    first, second = lanes(small, 2, {})
    while step_ready([first, second], np.random.default_rng(0), lambda lane: True):
        pass
    assert (first.core.steps, second.core.steps) == (4, 3) and not first.active


def test_each_lane_counts_as_an_actor_in_the_schedules_and_the_expert_budget():
    cfg = actor_config("udwer", "actor.envs=4", "run.actors=2", "control.expert_budget=800")
    core = ActorCore(cfg, 5, 8, 4, Expert())
    assert core.control.budget == 100
    core.steps = 10
    assert core.global_step == 80


def test_a_resumed_lane_draws_new_numbers_not_the_dead_incarnations():
    cfg = actor_config("ddqn")

    def draws(resume_at: int | None) -> np.ndarray:
        core = ActorCore(cfg, 2, 8, 4, None)
        if resume_at is not None:
            core.resume(resume_at, 3, 3, 0, 0, 0, 0, 0, 0)
        return core.rng.random(5)

    fresh, resumed, again = draws(None), draws(1200), draws(1200)
    assert not np.allclose(fresh, resumed) and not np.allclose(resumed, draws(1300))
    np.testing.assert_array_equal(resumed, again)                 # still a function of the seed and the steps
    assert not np.allclose(fresh, ActorCore(cfg, 3, 8, 4, None).rng.random(5))


@pytest.mark.parametrize("envs", [0, 257])
def test_actor_envs_out_of_range_is_rejected_by_name(envs):
    with pytest.raises(ConfigError, match=f"actor.envs = {envs}: must be in \\[1, 256\\]"):
        load_config(overrides=[f"actor.envs={envs}"])


def test_a_person_as_the_expert_needs_one_env_per_process():
    with pytest.raises(ConfigError, match="actor.envs = 2: a person as the expert"):
        load_config(overrides=["actor.envs=2", 'expert.backend="human"'])
    assert load_config(overrides=["actor.envs=2", 'expert.backend="human"', 'run.algo="ddqn"']).logical_actors == 2
