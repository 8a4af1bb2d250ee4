"""The levers on a person's cost, actor side: an expert that keeps control until the agent agrees, and an
adaptive λ that asks less once the agent agrees with the expert."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from actors.control import ControlTransfer
from actors.core import ActorCore
from learner.network import QNetwork
from protocol.config import load_config
from protocol.messages import InterventionReply, InterventionRequest, PolicyWeights

OBS = np.zeros(8, np.float32)


def actor(*overrides: str) -> tuple[ActorCore, list[InterventionRequest]]:
    """An actor at a fixed λ = 1 whose expert always answers action 2."""
    asked: list[InterventionRequest] = []

    def ask(request: InterventionRequest) -> InterventionReply:
        asked.append(request)
        return InterventionReply(action=2, intervene=True, expert_id="e", source="heuristic")

    cfg = load_config(overrides=["network.hidden=[16]", "control.mode=fixed", "control.threshold=1",
                                 "exploration.eps_start=0", "exploration.eps_end=0", *overrides])
    core = ActorCore(cfg, 0, 8, 4, ask)
    torch.manual_seed(0)
    core.set_weights(PolicyWeights(version=1, env_steps=0, updates=0, dropout=0.1,
                                   params=QNetwork(8, 4, [16], 0.1).export(), final=False))
    return core, asked


@pytest.mark.parametrize("until_agree, sources", [
    (False, ["heuristic", "agent", "agent", "agent"]),
    (True, ["heuristic", "heuristic", "heuristic", "agent"])])
def test_an_expert_that_took_over_keeps_control_until_the_agent_proposes_its_action(until_agree, sources):
    """b ≥ λ only at the first step; the agent proposes 0, 1, then the expert's 2 (the hold's last step), then 3."""
    core, asked = actor(f"control.until_agree={str(until_agree).lower()}")
    got = [core.decide(OBS, proposal, b).source for proposal, b in ((0, 2.0), (1, 0.0), (2, 0.0), (3, 0.0))]
    assert got == sources and len(asked) == sources.count("heuristic")


def test_the_hold_ends_with_the_episode_and_with_the_budget():
    core, _ = actor("control.until_agree=true", "control.expert_budget=2")
    assert core.decide(OBS, 0, 2.0).source == "heuristic"
    core.observe(OBS, core.decide(OBS, 0, 0.0), 0.0, OBS, True, False)       # the hold's step ends the episode
    assert not core.expert_holds and core.decide(OBS, 0, 0.0).source == "agent"
    core.decide(OBS, 0, 2.0)
    assert core.control.used == 2 and core.decide(OBS, 0, 0.0).source == "agent"


def test_the_adaptive_target_shrinks_with_the_agents_agreement_with_the_expert():
    ctrl = ControlTransfer("adaptive", 1.0, 0.4, 0.4, 0, 100, budget=10**9, agree_window=4)
    assert ctrl.target_rate(0) == pytest.approx(0.4)
    ctrl.record_agreement(True)                                # one lucky agreement: 1 of the 4 it needs
    assert ctrl.agreement == 0.25 and ctrl.target_rate(0) == pytest.approx(0.3)
    for agreed in (False, True, True, True):                   # the window keeps the last 4: 3 of them agreed
        ctrl.record_agreement(agreed)
    assert ctrl.agreement == 0.75 and ctrl.target_rate(0) == pytest.approx(0.1)
    ctrl.record_agreement(True)
    assert ctrl.agreement == 1.0 and ctrl.target_rate(0) == pytest.approx(0.04)   # never below a tenth
    assert ControlTransfer("adaptive", 1.0, 0.4, 0.4, 0, 100, budget=10).target_rate(0) == pytest.approx(0.4)


def test_an_actor_counts_agreement_on_its_expert_steps_only():
    core, _ = actor("control.agree_window=10")
    for proposal, b in ((2, 2.0), (0, 2.0), (1, 0.0), (2, 2.0)):              # the third step is the agent's
        core.decide(OBS, proposal, b)
    assert list(core.control.agreed) == [True, False, True]


def test_a_demonstration_is_the_experts_first_steps_whatever_b_and_lambda_say():
    core, asked = actor("control.demo_steps=3", "control.mode=adaptive", "control.rate_start=0", "control.rate_end=0")
    sources = []
    for _ in range(5):
        decision = core.decide(OBS, 0, 0.0)
        core.observe(OBS, decision, 0.0, OBS, False, False)
        sources.append(decision.source)
    assert sources == ["heuristic"] * 3 + ["agent"] * 2 and len(asked) == 3    # a zero target rate never asks
    assert core.handovers == 1


def learner(*overrides: str):
    from learner.core import LearnerCore
    cfg = load_config(overrides=["learner.buffer_size=256", "learner.batch_size=16", "learner.learning_starts=32",
                                 "transport.chunk_size=16", "network.hidden=[16]", *overrides])
    return LearnerCore(cfg, 4, 3)


def chunk(seq: int):
    from protocol.messages import SOURCES, chunk_of
    rng = np.random.default_rng(seq)
    return chunk_of(0, seq, [(rng.normal(size=4), int(rng.integers(3)), float(rng.normal()), rng.normal(size=4),
                              False, False, 0.99, float(rng.random()), SOURCES.index("heuristic"), 0, 0, 0)
                             for _ in range(16)], 4)


def test_pretraining_runs_at_once_when_the_replay_first_holds_learning_starts_rows_beside_the_replay_ratio():
    plain, pre = learner(), learner("learner.pretrain_updates=50")
    for core in (plain, pre):
        core.ingest(chunk(0))
        assert core.updates_due() == 0                          # 16 rows: below learning_starts
        core.ingest(chunk(1))
    assert (plain.updates_due(), pre.updates_due()) == (0, 50)
    assert pre.train(20) == 20 and pre.updates_due() == 30      # a pass bounded by its caller goes on next pass
    pre.train()
    for core in (plain, pre):
        core.ingest(chunk(2))
    due = round(plain.cfg.learner.updates_per_insert * 16)
    assert plain.updates_due() == pre.updates_due() == due       # then the same replay ratio for both
    assert plain.credits([0], {})[0].allowed_steps == pre.credits([0], {})[0].allowed_steps
    pre.train()
    restored = learner("learner.pretrain_updates=50")
    restored.load_state_dict(pre.state_dict())
    assert restored.pretrained == 50 and restored.ddqn.updates == 50 + due and restored.updates_due() == 0
