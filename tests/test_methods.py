"""protocol.methods: every method names replay parts that exist, the learner builds exactly those, the
sampler alone decides how it takes priorities, and no code outside the table and its registries knows a
method by name."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest

from learner import sampling, weighting
from learner.core import OBJECTIVES as OBJECTIVE_CLASSES
from learner.core import LearnerCore
from learner.sampling import SAMPLERS, PrioritizedSampler, make_sampler
from learner.weighting import WEIGHTINGS, make_weighting
from protocol import methods
from protocol.config import PART_SECTIONS, ConfigError, load_config
from protocol.cost import GATES
from protocol.messages import SOURCES, chunk_of
from protocol.methods import METHODS, OBJECTIVES, QUERIES, method

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("protocol", "actors", "learner", "expert_service", "deploy")
TABLE = {Path(methods.__file__), Path(weighting.__file__), Path(sampling.__file__)}

OBS_DIM, N_ACTIONS = 4, 3
SMALL = ["learner.buffer_size=256", "learner.batch_size=16", "learner.learning_starts=16",
         "transport.chunk_size=16", "network.hidden=[16]", "bc.steps=32", "bc.updates=10"]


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
        assert m.weighting in methods.WEIGHTINGS, f"{name}: weighting {m.weighting!r} is not registered"
        assert m.sampler in methods.SAMPLERS, f"{name}: sampler {m.sampler!r} is not registered"
        assert m.summary.strip(), name
        assert m.uses_expert is (m.query != "none")
        assert m.gate in GATES and (m.gate == "none") is not m.uses_expert, name
        # the agent asks (takeover): robot-gated; the expert decides (watch): a person watches every step
        assert m.gate != "human" or m.query == "watch", name
        assert (m.gate == "demo") is (m.query == "demo"), name
        assert m.objective in OBJECTIVES and (m.objective == "td" or not m.imitation), name
    assert methods.DEFAULT in METHODS and methods.without_expert()


def test_the_table_and_the_learner_register_the_same_parts_each_reading_a_real_section():
    assert set(WEIGHTINGS) == set(methods.WEIGHTINGS) and set(SAMPLERS) == set(methods.SAMPLERS)
    cfg = small_config(methods.DEFAULT)
    for section in PART_SECTIONS:
        assert hasattr(cfg, section), f"no config section [{section}]"
    for name in WEIGHTINGS:                    # each is made from the section the table names for it
        assert make_weighting(name, cfg) is not None
    for name in SAMPLERS:
        assert make_sampler(name, cfg).draws_after_each_update in (True, False)


@pytest.mark.parametrize("algo", sorted(METHODS))
def test_a_method_validates_exactly_the_sections_its_parts_read(algo):
    cfg = small_config(algo)
    m = METHODS[algo]
    assert set(m.sections) == {methods.WEIGHTINGS[m.weighting], methods.SAMPLERS[m.sampler],
                               methods.QUERY_SECTIONS.get(m.query)} - {None}
    for section in PART_SECTIONS:
        assert cfg.uses(section) is (section in m.sections), section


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
    capacity = cfg.learner.buffer_size
    parts = [(core.replay.weighting, WEIGHTINGS[m.weighting], methods.WEIGHTINGS[m.weighting]),
             (core.replay.sampler, SAMPLERS[m.sampler], methods.SAMPLERS[m.sampler])]
    for built, factory, section in parts:
        assert type(built) is type(factory(getattr(cfg, section) if section else None, capacity))
    assert type(core.ddqn) is OBJECTIVE_CLASSES[m.objective]
    if m.objective == "td":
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
    with pytest.raises(ValueError, match=r"unknown method 'td3' \(known: udwer, eq5, uniform, phil, ddqn, bc, hgdagger, "
                                         r"thrifty\)"):
        method("td3")
    with pytest.raises(ConfigError) as err:
        load_config(overrides=["run.algo=td3"])
    assert "run.algo" in str(err.value) and "'td3'" in str(err.value)
    cfg = load_config(overrides=SMALL)
    cfg.run.algo = "td3"                    # past validation: the learner still refuses it by name
    with pytest.raises(ValueError, match="'td3'"):
        LearnerCore(cfg, OBS_DIM, N_ACTIONS)


class CountedDraws:
    """The replay's own sampler, counting the batches of each draw the learner asks of it."""

    def __init__(self, sampler) -> None:
        self.sampler, self.draws = sampler, []
        self.draws_after_each_update = sampler.draws_after_each_update

    def __getattr__(self, name):
        return getattr(self.sampler, name)

    def sample_many(self, size, batch, count, rng, step):
        self.draws.append(count)
        return self.sampler.sample_many(size, batch, count, rng, step)


@pytest.mark.parametrize("algo", sorted(METHODS))
def test_the_sampler_decides_whether_a_pass_is_drawn_at_once(algo):
    core = LearnerCore(small_config(algo), OBS_DIM, N_ACTIONS)
    core.ingest(expert_chunk(0))
    counted = core.replay.sampler = CountedDraws(core.replay.sampler)
    assert core.train(5) == 5
    assert counted.draws == ([1] * 5 if counted.sampler.draws_after_each_update else [5]), algo


def test_a_prioritised_sampler_takes_phils_priorities_from_each_update():
    """Every entry starts at the first max priority; after updates the sampled ones carry |δ| + the expert
    bonus, and the learner never wrote a priority itself."""
    cfg = small_config(next(name for name, m in METHODS.items() if m.sampler == "prioritized"))
    core = LearnerCore(cfg, OBS_DIM, N_ACTIONS)
    assert isinstance(core.replay.sampler, PrioritizedSampler)
    core.ingest(expert_chunk(0))
    tree = core.replay.sampler.tree
    before = tree.get(np.arange(32)).copy()
    np.testing.assert_array_equal(before, 1.0)
    core.train(3)
    after = tree.get(np.arange(32))
    assert np.count_nonzero(after != before) > 0
    # every row is the expert's: the bonus exp(clip(adv)) > 0 lifts each new priority above eps^alpha
    assert np.all(after[after != before] > cfg.phil.eps ** cfg.phil.alpha)


NAMES = set(METHODS)
PARTS = set(methods.WEIGHTINGS) | set(methods.SAMPLERS)
ALGO_SETTING = re.compile(r"algo\s*=\s*\\?[\"']?(" + "|".join(sorted(NAMES)) + r")\b")
ALLOWED = {(Path("deploy/cli.py"), "udwer"): "the command's and the installed package's own name"}


def method_names_in(source: str, where: Path) -> list[str]:
    """Where ``source`` (the file ``where`` of the repository) names a method: a string that is a
    method's name or sets run.algo to one, or a comparison with a method's or a replay part's name."""
    found = []
    for node in ast.walk(ast.parse(source, str(where))):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            if (node.value in NAMES and (where, node.value) not in ALLOWED) or ALGO_SETTING.search(node.value):
                found.append(f"{node.lineno}: {node.value!r}")
        elif isinstance(node, ast.Compare):
            for operand in (node.left, *node.comparators):
                if isinstance(operand, ast.Constant) and operand.value in PARTS:
                    found.append(f"{node.lineno}: compares with {operand.value!r}")
    return found


def test_no_code_outside_the_table_names_a_method():
    offenders = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            if path not in TABLE and (found := method_names_in(path.read_text(), path.relative_to(ROOT))):
                offenders[str(path.relative_to(ROOT))] = found
    assert not offenders, f"method names outside protocol/methods.py and the learner's registries: {offenders}"


@pytest.mark.parametrize("source", ['if cfg.run.algo == "phil":\n    pass\n', 'cfg.method.sampler != "prioritized"\n',
                                    "overrides = ['run.algo=\"ddqn\"']\n", 'weights = {"eq5": 1}\n',
                                    'parser = make(prog="uniform")\n'])
def test_the_scan_sees_each_way_of_naming_a_method(source):
    assert method_names_in(source, Path("deploy/cli.py")), source
    assert not method_names_in('parser = make(prog="udwer")\n', Path("deploy/cli.py"))
