"""The transport-free cores: one transition schema end to end, LearnerCore's ingest/train/state, ActorCore's
decisions and what it emits."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from actors.core import ActorCore, Decision
from actors.outcomes import outcome_rule
from expert_service.lunar_lander import heuristic_pilot
from learner.core import LearnerCore
from learner.metrics import learner_metrics
from learner.network import QNetwork
from learner.progress import Progress
from learner.replay import Batch, ReplayBuffer
from learner.state import object_state
from learner.weighting import UniformWeighting
from protocol.codec import ProtocolError, decode, encode
from protocol.config import load_config
from protocol.envs import make_env
from protocol.messages import (
    SOURCES,
    TRANSITION_COLUMNS,
    InterventionReply,
    InterventionRequest,
    PolicyWeights,
    Transition,
    TransitionChunk,
    chunk_of,
)

OBS_DIM, N_ACTIONS = 4, 3
SMALL = ["learner.buffer_size=256", "learner.batch_size=16", "learner.learning_starts=32", "learner.weights_every=5",
         "learner.target_update_every=7", "transport.chunk_size=16", "network.hidden=[16]"]



def rows(n: int, seed: int, obs_dim: int = OBS_DIM) -> list[Transition]:
    """``n`` transitions whose every column varies by row (so a misplaced column or row shows)."""
    rng = np.random.default_rng(seed)
    return [Transition(obs=rng.normal(size=obs_dim).astype(np.float32), action=int(rng.integers(N_ACTIONS)),
                       reward=float(rng.normal()), next_obs=rng.normal(size=obs_dim).astype(np.float32),
                       terminated=bool(rng.random() < 0.3), truncated=bool(rng.random() < 0.3),
                       discount=float(rng.uniform(0.5, 1.0)), b=float(rng.lognormal()),
                       source=int(rng.integers(len(SOURCES))), agent_action=int(rng.integers(N_ACTIONS)),
                       policy_version=int(rng.integers(100)), episode=int(rng.integers(100)))
            for _ in range(n)]


def chunk(seq: int, n: int = 16, actor_id: int = 0, obs_dim: int = OBS_DIM) -> TransitionChunk:
    return chunk_of(actor_id, seq, rows(n, seed=1000 * actor_id + seq, obs_dim=obs_dim), obs_dim)


# =============================================================== (a) one schema


def test_every_view_of_a_transition_has_every_column():
    names = set(TRANSITION_COLUMNS)
    assert Transition._fields == tuple(TRANSITION_COLUMNS)
    assert [f.name for f in dataclasses.fields(TransitionChunk)] == [*TRANSITION_COLUMNS, "actor_id", "seq"]
    replay = ReplayBuffer(8, OBS_DIM, UniformWeighting())
    assert set(replay.columns) >= names
    for name, spec in TRANSITION_COLUMNS.items():
        assert replay.columns[name].dtype == np.dtype(spec.dtype)
        assert replay.columns[name].ndim == spec.ndim
    assert {f.name for f in dataclasses.fields(Batch)} >= names | {"expert", "weight", "index"}


def test_every_column_survives_the_way_from_actor_to_batch():
    """chunk_of → encode → decode → ReplayBuffer.add → sample: each sampled row is the row that went in."""
    sent = rows(40, seed=7)
    received = decode(encode(chunk_of(3, 9, sent, OBS_DIM)), TransitionChunk)
    assert (received.actor_id, received.seq, len(received)) == (3, 9, 40)
    replay = ReplayBuffer(64, OBS_DIM, UniformWeighting())
    replay.add(received)
    batch = replay.sample(200, np.random.default_rng(0))
    assert len(set(batch.index.tolist())) > 20
    for name, spec in TRANSITION_COLUMNS.items():
        column = getattr(batch, name)
        assert column.dtype == np.dtype(spec.dtype), name
        want = np.asarray([getattr(sent[i], name) for i in batch.index], spec.dtype)
        np.testing.assert_array_equal(column, want, err_msg=name)
    np.testing.assert_array_equal(batch.expert, batch.source != SOURCES.index("agent"))
    assert batch.expert.any() and not batch.expert.all()


# =============================================================== (b) LearnerCore


def learner(algo: str = "udwer", *overrides: str) -> LearnerCore:
    return LearnerCore(load_config(overrides=[f"run.algo={algo}", *SMALL, *overrides]), OBS_DIM, N_ACTIONS)


def counters(core: LearnerCore) -> dict:
    replay = core.replay
    return {"replay": (replay.inserted, replay.size, replay.cursor, replay.expert_fraction),
            "weighting": {k: v for k, v in vars(replay.weighting).items() if not isinstance(v, np.ndarray)},
            "ledgers": {i: (ledger.contiguous, ledger.stored, ledger.duplicates, ledger.gaps, sorted(ledger.received))
                        for i, ledger in core.ledgers.items()},
            "sources": dict(core.steps_by_source), "version": core.version, "updates": core.ddqn.updates,
            "errors": core.content_errors, "credits": core.credits([0], {})}


def params(core: LearnerCore) -> list[np.ndarray]:
    return core.weights().params


@pytest.mark.parametrize("algo,options", [("udwer", ()), ("phil", ()), ("eq5", ()),
                                          ("udwer", ("learner.target_tau=0.1", "learner.churn_weight=0.5"))],
                         ids=["udwer", "phil", "eq5", "udwer-soft-target-churn"])
def test_a_restored_learner_continues_exactly(algo, options):
    original = learner(algo, *options)
    for seq in range(4):
        assert original.ingest(chunk(seq))
    original.train(20)
    assert original.ddqn.updates == 20
    state = copy.deepcopy(original.state_dict())
    torch_rng = torch.get_rng_state()
    expected_weights = params(original)

    restored = learner(algo, *options)
    torch.manual_seed(999)
    restored.load_state_dict(state)
    assert torch.equal(torch.get_rng_state(), torch_rng)
    assert counters(restored) == counters(original)
    for a, b in zip(params(restored), expected_weights):
        np.testing.assert_array_equal(a, b)

    results = []
    for core in (original, restored):
        torch.set_rng_state(torch_rng)      # one process holds both: each continues from the snapshot's RNG
        assert core.ingest(chunk(4))
        assert core.train(12) == 12 and core.version == 32 // 5       # 20 → 32 updates: two new versions
        results.append((core.last_stats, params(core), counters(core)))
    (stats_a, params_a, counters_a), (stats_b, params_b, counters_b) = results
    assert stats_a == stats_b
    for a, b in zip(params_a, params_b):
        np.testing.assert_array_equal(a, b)
    assert counters_a == counters_b
    batch_a = original.replay.sample(16, original.rng)
    batch_b = restored.replay.sample(16, restored.rng)
    np.testing.assert_array_equal(batch_a.index, batch_b.index)
    np.testing.assert_array_equal(batch_a.weight, batch_b.weight)


@pytest.mark.parametrize("q_filter, filter_below", [(False, 0.0), (True, 0.0), (False, 0.999)])
def test_the_learner_measures_its_trust_and_steers_by_it_only_with_the_q_filter(q_filter, filter_below):
    """With the filter off and a floor of 0.999 the filter comes on at the first update whose verdicts
    take the trust below the floor, and steers from then on, a restored learner included."""
    settings = (f"imitation.q_filter={str(q_filter).lower()}", f"imitation.filter_below={filter_below}")
    core = learner("udwer", *settings, "imitation.filter_tolerance=0", "imitation.trust_horizon=5")
    assert core.ddqn.q_filter == q_filter
    for seq in range(6):
        assert core.ingest(chunk(seq))
    assert core.train(30) == 30
    assert 0 < core.trust.passed < core.trust.rows
    assert core.trust.value < 1.0
    assert core.last_stats["expert_trust"] == core.trust.value and "expert_pass" in core.last_stats
    filtering = q_filter or filter_below > 0
    assert core.trust.filtering == core.ddqn.q_filter == filtering
    assert core.trust.figures()["filter_since_update"] == (None if not filtering else 0 if q_filter else 1)
    steered = core.trust.value if filtering else 1.0
    assert core.expert_scale() == steered
    restored = learner("udwer", *settings)
    restored.load_state_dict(copy.deepcopy(core.state_dict()))
    assert object_state(restored.trust) == object_state(core.trust)
    assert restored.ddqn.q_filter == filtering and restored.expert_scale() == steered
    assert core.ingest(chunk(6)) and core.train(1) == 1
    assert core.replay.sampler.expert_scale == core.replay.weighting.expert_scale == steered


def test_the_expert_share_decays_over_updates_and_the_batches_follow_it():
    """``udwer.share_decay_updates``: the expert share falls linearly from h to h·share_end_ratio, and
    each pass's batches are drawn with the share of its first update."""
    core = learner("udwer", "udwer.share_decay_updates=40", "udwer.share_end_ratio=0.2")
    assert core.expert_scale() == 1.0
    for seq in range(6):
        assert core.ingest(chunk(seq))
    assert core.train(20) == 20
    assert core.expert_scale() == pytest.approx(0.6)
    assert core.train(20) == 20
    assert core.replay.sampler.expert_scale == pytest.approx(0.6)
    assert core.expert_scale() == pytest.approx(0.2)
    assert core.ingest(chunk(6)) and core.train(1) == 1
    assert core.replay.sampler.expert_scale == core.replay.weighting.expert_scale == pytest.approx(0.2)
    assert learner("udwer").expert_scale() == 1.0


def test_the_expert_share_is_held_for_share_decay_start_updates_before_it_decays():
    core = learner("udwer", "udwer.share_decay_start=20", "udwer.share_decay_updates=40", "udwer.share_end_ratio=0.2")
    for seq in range(6):
        assert core.ingest(chunk(seq))
    assert core.train(20) == 20
    assert core.expert_scale() == 1.0
    assert core.train(20) == 20
    assert core.expert_scale() == pytest.approx(0.6)
    assert core.train(20) == 20
    assert core.expert_scale() == pytest.approx(0.2)


@pytest.mark.parametrize("algo", ["udwer", "phil"])
def test_the_churn_term_draws_reference_rows_from_the_replay_and_reports_its_loss(algo):
    """With ``learner.churn_weight`` every batch brings as many reference rows as it has, and the learner's
    stats (hence its metrics) carry the term; without, neither."""
    for weight in (0.0, 0.5):
        core = learner(algo, f"learner.churn_weight={weight}")
        for seq in range(4):
            assert core.ingest(chunk(seq))
        assert core.train(6) == 6
        assert ("churn_loss" in core.last_stats) is (weight > 0)
        assert ("churn_loss" in learner_metrics(core, Progress(None, 10, 0), 0, None)) is (weight > 0)
        batch = core.replay.sample(16, core.rng, reference=weight > 0)
        if weight:
            assert core.last_stats["churn_loss"] > 0
            assert batch.reference_obs.shape == (16, OBS_DIM)
        else:
            assert batch.reference_obs is None


def test_an_imitation_baseline_ignores_the_churn_term_and_the_soft_target():
    core = learner("thrifty", "learner.churn_weight=0.5", "learner.target_tau=0.1")
    assert not core.reference_rows
    for seq in range(4):
        assert core.ingest(chunk(seq))
    assert core.train(6) == 6 and "churn_loss" not in core.last_stats


def test_the_reference_rows_are_drawn_uniformly_whatever_the_sampler():
    """Batches of 90 % expert rows (``udwer.expert_share``), reference rows at the replay's expert share."""
    core = learner("udwer", "udwer.expert_share=0.9")
    for seq in range(8):
        assert core.ingest(chunk(seq))
    row_of = {row.tobytes(): i for i, row in enumerate(core.replay.columns["obs"][: core.replay.size])}
    assert len(row_of) == core.replay.size == 128
    batches = core.replay.sample_many(16, 200, np.random.default_rng(3), reference=True)
    drawn = np.array([row_of[row.tobytes()] for batch in batches for row in batch.reference_obs])
    assert np.mean([batch.expert.mean() for batch in batches]) > 0.85
    assert abs(core.replay.expert[drawn].mean() - core.replay.expert_fraction) < 0.03
    assert np.bincount(drawn, minlength=128).min() > 0


def test_a_duplicate_chunk_is_not_stored_again():
    core = learner()
    first = chunk(0)
    assert core.ingest(first)
    before = counters(core)
    assert core.ingest(decode(encode(first), TransitionChunk)) is False
    after = counters(core)
    assert after["replay"] == before["replay"] and after["sources"] == before["sources"]
    assert after["ledgers"][0][2] == before["ledgers"][0][2] + 1        # counted as a duplicate
    assert sum(after["sources"].values()) == 16
    sources = chunk(0).source
    assert core.steps_by_source == {SOURCES[c]: int((sources == c).sum()) for c in np.unique(sources)}
    assert core.expert_steps == int((sources != SOURCES.index("agent")).sum())


@pytest.mark.parametrize("bad,problem", [
    (lambda: chunk(0, obs_dim=OBS_DIM + 2), "observations of width 6, env has 4"),
    (lambda: chunk(0, actor_id=5), "unknown actor 5"),
    (lambda: dataclasses.replace(chunk(0), action=np.full(16, N_ACTIONS, np.int64)), "action index"),
])
def test_an_unusable_chunk_raises_and_is_counted(bad, problem):
    core = learner()
    with pytest.raises(ValueError, match=problem):
        core.ingest(bad())
    assert core.content_errors == 1
    assert core.replay.inserted == 0 and core.ledgers[0].stored == 0
    assert core.ingest(chunk(0))                                     # seq 0 was not consumed by the bad one


def test_training_never_runs_ahead_of_the_replay_ratio():
    core = learner()
    core.ingest(chunk(0))
    assert core.updates_due() == 0 and core.train(100) == 0 and core.ddqn.updates == 0   # before warm-up
    for seq in range(1, 4):
        core.ingest(chunk(seq))
    due = round(core.cfg.learner.updates_per_insert * (64 - 32))
    assert due > 0 and core.updates_due() == due
    assert core.train(100) == due
    assert core.ddqn.updates == due and core.version == due // 5 and core.updates_due() == 0


# =============================================================== (c) ActorCore


def actor_config(algo: str = "udwer", *overrides: str):
    return load_config(overrides=[f"run.algo={algo}", "network.hidden=[16]", "control.mode=fixed", *overrides])


def weights(obs_dim: int, n_actions: int, zero: bool = False, version: int = 3) -> PolicyWeights:
    torch.manual_seed(0)
    params = QNetwork(obs_dim, n_actions, [16], 0.1).export()
    if zero:
        params = [np.zeros_like(p) for p in params]
    return PolicyWeights(version=version, env_steps=0, updates=0, dropout=0.1, params=params, final=False)


class Expert:
    """The documented ``ask`` interface: a request in, a reply (or None: no answer in time) out."""

    def __init__(self, action: int = 2, source: str = "noisy", intervene: bool = True, answers: bool = True):
        self.action, self.source, self.intervene, self.answers = action, source, intervene, answers
        self.requests: list[InterventionRequest] = []

    def __call__(self, request: InterventionRequest) -> InterventionReply | None:
        self.requests.append(request)
        if not self.answers:
            return None
        return InterventionReply(action=self.action, intervene=self.intervene, expert_id="test", source=self.source)


def actor(cfg, ask, obs_dim: int = 8, n_actions: int = 4, **weights_kw) -> ActorCore:
    core = ActorCore(cfg, 0, obs_dim, n_actions, ask)
    core.set_weights(weights(obs_dim, n_actions, **weights_kw))
    return core


OBS = np.linspace(-1, 1, 8, dtype=np.float32)


def test_a_takeover_at_b_at_least_lambda_acts_as_the_expert_replied():
    # zero weights: every MC pass gives the same Q, so b is exactly tau^-1 = 0.5
    expert = Expert(action=2, source="noisy")
    core = actor(actor_config("udwer", "uncertainty.tau_inv=0.5", "control.threshold=0.5"), expert, zero=True)
    decision = core.select(OBS)
    assert decision == Decision(action=2, b=0.5, source="noisy", agent_action=0, watched=True)
    assert decision.by_expert
    (request,) = expert.requests
    assert (request.kind, request.actor_id, request.episode, request.step, request.agent_action, request.b,
            request.n_actions) == ("takeover", 0, 0, 0, 0, 0.5, 4)
    np.testing.assert_array_equal(request.obs, OBS)
    assert core.control.used == 1

    unasked = Expert()
    above = actor(actor_config("udwer", "uncertainty.tau_inv=0.5", f"control.threshold={float(np.nextafter(0.5, 1))!r}"),
                  unasked, zero=True)
    assert above.control.threshold > 0.5
    decisions = [above.select(OBS) for _ in range(50)]
    assert unasked.requests == [] and {d.source for d in decisions} == {"agent"}


def test_an_expert_that_does_not_answer_leaves_the_step_to_the_agent():
    expert = Expert(answers=False)
    core = actor(actor_config("eq5", "control.threshold=0", "exploration.eps_start=0", "exploration.eps_end=0"),
                 expert)
    decision = core.select(OBS)
    assert len(expert.requests) == 1
    assert decision.source == "agent" and decision.action == decision.agent_action
    assert core.control.used == 0


def test_the_expert_acts_within_its_budget():
    expert = Expert(action=1, source="heuristic")
    core = actor(actor_config("uniform", "control.threshold=0", "control.expert_budget=3"), expert)
    sources = [core.select(OBS).source for _ in range(10)]
    assert sources[:3] == ["heuristic"] * 3 and set(sources[3:]) == {"agent"}
    assert len(expert.requests) == 3


def test_a_watching_expert_sees_every_step_and_takes_over_when_it_says():
    watcher = Expert(intervene=False, source="heuristic")
    core = actor(actor_config("phil"), watcher)
    assert {core.select(OBS).source for _ in range(5)} == {"agent"}
    assert [r.kind for r in watcher.requests] == ["watch"] * 5
    watcher.intervene = True
    decision = core.select(OBS)
    assert (decision.source, decision.action) == ("heuristic", watcher.action)
    assert len(watcher.requests) == 6 and core.control.used == 1


def test_ddqn_never_asks():
    def ask(request):
        raise AssertionError("ddqn asked the expert")

    core = actor(actor_config("ddqn", "control.threshold=0"), ask)
    assert {core.select(OBS).source for _ in range(30)} == {"agent"}


def play_episode(core: ActorCore, env, seed: int):
    """One episode through the core as the actor's loop runs it; (decisions, rows, summaries, rewards)."""
    obs, _ = env.reset(seed=seed)
    decisions, out, summaries, rewards = [], [], [], []
    while not summaries:
        decision = core.select(obs)
        next_obs, reward, terminated, truncated, _ = env.step(decision.action)
        new_rows, summary = core.observe(obs, decision, float(reward), next_obs, terminated, truncated)
        decisions.append(decision)
        rewards.append(float(reward))
        out += new_rows
        summaries += [summary] if summary is not None else []
        obs = next_obs
    return decisions, out, summaries[0], rewards, (terminated, truncated)


def test_observe_emits_each_step_once_with_its_source_and_the_episode_summary():
    """LunarLander, the heuristic pilot taking over for the first 60 steps, then the agent."""
    env = make_env("LunarLander-v3")
    pilot = heuristic_pilot("LunarLander-v3")

    def ask(request: InterventionRequest) -> InterventionReply:
        return InterventionReply(action=pilot(request.obs), intervene=True, expert_id="pilot", source="heuristic")

    core = actor(actor_config("udwer", "control.threshold=0", "control.expert_budget=60"), ask, version=7)
    decisions, out, summary, rewards, (terminated, truncated) = play_episode(core, env, seed=1)
    env.close()
    n = len(decisions)
    assert len(out) == n                                       # every env step yields exactly one transition
    assert [d.source for d in decisions[:60]] == ["heuristic"] * 60 and {d.source for d in decisions[60:]} == {"agent"}
    for decision, row in zip(decisions, out):
        assert row.source == SOURCES.index(decision.source)
        assert (row.action, row.agent_action, row.b) == (decision.action, decision.agent_action, decision.b)
        assert (row.policy_version, row.episode) == (7, 0)
    assert summary.outcome == outcome_rule("LunarLander-v3")(terminated, truncated, rewards[-1])
    assert summary.outcome == ("timeout" if truncated else "success" if rewards[-1] > 0 else "failure")
    assert (summary.actor_id, summary.episode, summary.length, summary.expert_steps, summary.env_steps,
            summary.policy_version) == (0, 0, n, 60, n, 7)
    assert summary.ret == pytest.approx(sum(rewards))
    assert (core.episodes, core.ep_len, core.ep_expert, core.expert_steps) == (1, 0, 0, 60)
    chunk_of(0, 0, out, 8).validate()                          # the rows make a valid chunk


@pytest.mark.parametrize("max_steps,outcome", [(None, "failure"), (5, "success")])
def test_the_episode_outcome_is_the_env_family_rule(max_steps, outcome):
    """CartPole under ddqn: a fallen pole is a failure, balancing to the time limit a success."""
    env = make_env("CartPole-v1", **({"max_episode_steps": max_steps} if max_steps else {}))
    core = actor(actor_config("ddqn", "run.env_id=CartPole-v1", "exploration.eps_start=0", "exploration.eps_end=0"),
                 None, obs_dim=4, n_actions=2)
    _, out, summary, _, (terminated, truncated) = play_episode(core, env, seed=0)
    env.close()
    assert (terminated, truncated) == ((True, False) if max_steps is None else (False, True))
    assert summary.outcome == outcome
    assert len(out) == summary.length and all(r.source == SOURCES.index("agent") for r in out)
    assert out[-1].terminated is terminated and out[-1].truncated is truncated


def test_an_actor_acts_on_the_learners_layer_norm_weights_and_names_weights_that_do_not_fit():
    cfg = actor_config("udwer", "network.layer_norm=true")
    learner = LearnerCore(cfg, 8, 4)
    sent = learner.weights()
    assert sent.layer_norm and len(sent.params) == 6
    received = decode(encode(sent), PolicyWeights)
    core = ActorCore(cfg, 0, 8, 4, Expert())
    core.set_weights(received)
    assert core.policy is not None
    with torch.no_grad():
        want = learner.ddqn.online.eval()(torch.from_numpy(OBS[None])).numpy()[0]
    np.testing.assert_allclose(core.policy.q_values(OBS), want, atol=1e-5, rtol=0)
    assert core.select(OBS).agent_action == int(np.argmax(want))
    with pytest.raises(ProtocolError, match="layer 1 has W .* sent as layer_norm = false"):
        core.set_weights(dataclasses.replace(received, layer_norm=False))
    with pytest.raises(ValueError, match="weights for 8→4, env LunarLander-v3 is 6→4"):
        ActorCore(cfg, 0, 6, 4, Expert()).set_weights(received)
