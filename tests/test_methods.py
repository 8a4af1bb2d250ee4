"""protocol.methods: every method names replay parts that exist, and the learner builds exactly those."""

from __future__ import annotations

import numpy as np
import pytest

from learner.core import LearnerCore
from learner.sampling import SAMPLERS
from learner.weighting import WEIGHTINGS
from protocol.config import ConfigError, load_config
from protocol.cost import GATES
from protocol.messages import SOURCES, chunk_of
from protocol.methods import METHODS, QUERIES, method

OBS_DIM, N_ACTIONS = 4, 3
SMALL = ["learner.buffer_size=256", "learner.batch_size=16", "learner.learning_starts=16",
         "transport.chunk_size=16", "network.hidden=[16]"]



def small_config(algo: str, *overrides: str):
    return load_config(overrides=[f"run.algo={algo}", *SMALL, *overrides])


def expert_chunk(seq: int, rows: int = 32) -> object:
    """A chunk every row of which the heuristic expert acted in (so the imitation term has rows to act on)."""
    rng = np.random.default_rng(seq)
    heuristic = SOURCES.index("heuristic")
    return chunk_of(0, seq, [
        (rng.normal(size=OBS_DIM), int(rng.integers(N_ACTIONS)), float(rng.normal()), rng.normal(size=OBS_DIM),
         False, False, 0.99, float(rng.random()), heuristic, int(rng.integers(N_ACTIONS)), 0, 0)
        for _ in range(rows)], OBS_DIM)


def test_every_method_is_well_formed():
    assert METHODS, "no methods"
    for name, m in METHODS.items():
        assert m.name == name
        assert m.query in QUERIES, name
        assert m.weighting in WEIGHTINGS, f"{name}: weighting {m.weighting!r} is not registered"
        assert m.sampler in SAMPLERS, f"{name}: sampler {m.sampler!r} is not registered"
        assert m.summary.strip(), name
        assert m.uses_expert is (m.query != "none")
        assert m.gate in GATES and (m.gate == "none") is not m.uses_expert, name
        # the agent asks (takeover): robot-gated; the expert decides (watch): a person watches every step
        assert m.gate != "human" or m.query == "watch", name
        # a prioritised sampler that never gets priorities would draw by the first max priority forever
        assert m.updates_priorities is (m.sampler == "prioritized"), name


def test_only_a_method_with_an_expert_imitates_it():
    for m in METHODS.values():
        assert not m.imitation or m.uses_expert, f"{m.name}: imitation without an expert"
    assert METHODS["ddqn"].query == "none" and not METHODS["ddqn"].imitation


@pytest.mark.parametrize("algo", sorted(METHODS))
def test_the_learner_builds_the_replay_parts_its_method_names(algo):
    cfg = small_config(algo, "imitation.weight=2.5")
    core = LearnerCore(cfg, OBS_DIM, N_ACTIONS)
    m = METHODS[algo]
    assert core.method is m
    assert type(core.replay.weighting) is type(WEIGHTINGS[m.weighting](cfg.udwer))
    assert type(core.replay.sampler) is type(SAMPLERS[m.sampler](cfg))
    assert core.ddqn.margin_weight == (2.5 if m.imitation else 0.0)
    assert core.ddqn.margin == cfg.imitation.margin


@pytest.mark.parametrize("algo", sorted(METHODS))
def test_the_imitation_term_trains_only_for_a_method_that_has_it(algo):
    """Expert rows in the replay: the margin loss appears in the update's stats iff the method imitates."""
    core = LearnerCore(small_config(algo), OBS_DIM, N_ACTIONS)
    assert core.ingest(expert_chunk(0))
    core.train(4)
    assert core.ddqn.updates == 4
    assert ("margin_loss" in core.last_stats) is METHODS[algo].imitation


def test_an_unknown_method_is_refused_by_name():
    with pytest.raises(ValueError, match=r"unknown method 'td3' \(known: udwer, eq5, uniform, phil, ddqn\)"):
        method("td3")
    with pytest.raises(ConfigError) as err:
        load_config(overrides=["run.algo=td3"])
    assert "run.algo" in str(err.value) and "'td3'" in str(err.value)
    cfg = load_config(overrides=SMALL)
    cfg.run.algo = "td3"                    # past validation: the learner still refuses it by name
    with pytest.raises(ValueError, match="'td3'"):
        LearnerCore(cfg, OBS_DIM, N_ACTIONS)
