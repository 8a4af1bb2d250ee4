"""protocol.config: defaults, TOML/JSON files, section.key=value overrides, and precise errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from protocol.config import Config, ConfigError, load_config, save_config, to_toml


def write(tmp_path, text: str, name: str = "run.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


# ---------------------------------------------------------------- loading


def test_defaults_load_and_equal_the_dataclass_defaults():
    cfg = load_config()
    assert isinstance(cfg, Config)
    assert cfg == Config()
    assert cfg.to_dict() == dataclasses.asdict(Config())
    # the sections a run needs are all there, with the documented default algorithm
    assert set(cfg.to_dict()) >= {"run", "network", "uncertainty", "control", "learner", "transport"}
    assert cfg.run.algo == "udwer"
    assert cfg.method.uses_expert


def test_default_instances_do_not_share_mutable_state():
    a, b = load_config(), load_config()
    a.network.hidden.append(7)
    assert b.network.hidden == Config().network.hidden


def test_toml_file_load(tmp_path):
    path = write(tmp_path, """
[run]
algo = "eq5"
seed = 3
stop_when_solved = false

[network]
hidden = [64, 32]

[learner]
lr = 1       # an int where a float is expected is fine and becomes a float
batch_size = 32
learning_starts = 64

[uncertainty]
scalar = "mean"
""")
    cfg = load_config(path)
    assert cfg.run.algo == "eq5"
    assert cfg.run.seed == 3
    assert cfg.run.stop_when_solved is False
    assert cfg.network.hidden == [64, 32]
    assert cfg.learner.lr == 1.0 and isinstance(cfg.learner.lr, float)
    assert cfg.learner.batch_size == 32
    assert cfg.uncertainty.scalar == "mean"
    # untouched values keep their defaults
    assert cfg.learner.gamma == Config().learner.gamma
    assert cfg.control == Config().control


def test_json_file_load_and_save_round_trip(tmp_path):
    cfg = load_config(overrides=["run.algo=ddqn", "network.hidden=[16]", "control.mode=fixed"])
    path = tmp_path / "config.json"
    save_config(cfg, path)
    assert json.loads(path.read_text())["run"]["algo"] == "ddqn"
    again = load_config(path)
    assert again == cfg
    assert not again.method.uses_expert


def test_overrides_list_form(tmp_path):
    cfg = load_config(overrides=[
        "learner.lr=2e-4",
        "learner.batch_size = 64",
        "network.hidden=[128, 64, 32]",
        "run.stop_when_solved=false",
        "run.env_id=CartPole-v1",          # bare string (not TOML) is taken as a string
        'run.algo="ddqn"',                 # quoted TOML string (no expert: any env will do)
        "uncertainty.tau_inv=0",           # int → float
    ])
    assert cfg.learner.lr == pytest.approx(2e-4)
    assert cfg.learner.batch_size == 64
    assert cfg.network.hidden == [128, 64, 32]
    assert cfg.run.stop_when_solved is False
    assert cfg.run.env_id == "CartPole-v1"
    assert cfg.run.algo == "ddqn"
    assert cfg.uncertainty.tau_inv == 0.0 and isinstance(cfg.uncertainty.tau_inv, float)


def test_overrides_win_over_file_and_later_overrides_win(tmp_path):
    path = write(tmp_path, "[run]\nseed = 5\nsteps = 1000\n")
    cfg = load_config(path, ["run.seed=9", "run.seed=11"])
    assert cfg.run.seed == 11
    assert cfg.run.steps == 1000


def test_actor_seeds_differ_and_depend_on_run_seed():
    cfg = load_config(overrides=["run.seed=1"])
    seeds = {cfg.actor_seed(i) for i in range(-1, 8)}
    assert len(seeds) == 9
    assert cfg.actor_seed(0) != load_config(overrides=["run.seed=2"]).actor_seed(0)


def test_epsilon_falls_to_eps_end_then_on_to_eps_final_unless_switched_off():
    default = load_config().exploration
    assert [default.epsilon(t) for t in (0, 10_000, 20_000, 60_000, 100_000, 500_000)] == pytest.approx(
        [0.3, 0.16, 0.02, 0.01, 0.0, 0.0])
    one = load_config(overrides=["exploration.eps_final_steps=0"]).exploration
    assert [one.epsilon(t) for t in (0, 10_000, 20_000, 500_000)] == pytest.approx([0.3, 0.16, 0.02, 0.02])
    floor = load_config(overrides=["exploration.eps_final=0.01"]).exploration
    assert [floor.epsilon(t) for t in (60_000, 100_000, 500_000)] == pytest.approx([0.015, 0.01, 0.01])


# ---------------------------------------------------------------- errors from a file


def test_file_unknown_section(tmp_path):
    path = write(tmp_path, "[bogus]\nx = 1\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(path) in str(err.value)
    assert "bogus" in str(err.value)


def test_file_unknown_key(tmp_path):
    path = write(tmp_path, "[learner]\nlearning_rate = 0.1\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(path) in str(err.value)
    assert "learner.learning_rate" in str(err.value)


@pytest.mark.parametrize("body,field", [
    ('[learner]\nlr = "fast"\n', "learner.lr"),
    ("[learner]\nbatch_size = 32.5\n", "learner.batch_size"),
    ("[learner]\nbatch_size = true\n", "learner.batch_size"),     # bool is not an int
    ("[learner]\nlr = true\n", "learner.lr"),                     # bool is not a float
    ("[run]\nstop_when_solved = 1\n", "run.stop_when_solved"),    # int is not a bool
    ("[run]\nalgo = 3\n", "run.algo"),
    ("[network]\nhidden = 64\n", "network.hidden"),
    ('[network]\nhidden = [64, "x"]\n', "network.hidden[1]"),
])
def test_file_wrong_type(tmp_path, body, field):
    path = write(tmp_path, body)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(path) in str(err.value)
    assert field in str(err.value)


@pytest.mark.parametrize("body,field", [
    ("[learner]\nlr = -0.001\n", "learner.lr"),
    ("[learner]\ngamma = 1.5\n", "learner.gamma"),
    ("[learner]\nlr = nan\n", "learner.lr"),
    ("[network]\ndropout = 0.0\n", "network.dropout"),
    ("[network]\nhidden = [0, 64]\n", "network.hidden"),
    ('[run]\nalgo = "ppo"\n', "run.algo"),
    ("[run]\nactors = 0\n", "run.actors"),
    ("[uncertainty]\npasses = 1\n", "uncertainty.passes"),
    ('[uncertainty]\nscalar = "max"\n', "uncertainty.scalar"),
    ('[control]\nmode = "magic"\n', "control.mode"),
    ("[transport]\nchunk_size = 5000\n", "transport.chunk_size"),
    ("[learner]\nbatch_size = 512\nbuffer_size = 100\n", "learner.buffer_size"),
])
def test_file_out_of_range(tmp_path, body, field):
    path = write(tmp_path, body)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(path) in str(err.value)
    assert field in str(err.value)


def test_file_section_not_a_table(tmp_path):
    path = write(tmp_path, "learner = 3\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(path) in str(err.value) and "learner" in str(err.value)


@pytest.mark.parametrize("name,text", [("bad.toml", "[learner\nlr = "), ("bad.json", "{not json")])
def test_file_unparsable(tmp_path, name, text):
    path = write(tmp_path, text, name)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(path) in str(err.value)


def test_file_missing(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(path) in str(err.value)


# ---------------------------------------------------------------- errors from overrides


@pytest.mark.parametrize("item,needle", [
    ("bogus.x=1", "bogus"),
    ("learner.nope=1", "learner.nope"),
    ("learner.lr=fast", "learner.lr"),
    ("learner.batch_size=1.5", "learner.batch_size"),
    ("run.stop_when_solved=1", "run.stop_when_solved"),
    ("network.hidden=[1, 2.5]", "network.hidden[1]"),
])
def test_override_errors_name_the_field(item, needle):
    with pytest.raises(ConfigError) as err:
        load_config(overrides=[item])
    assert needle in str(err.value)
    assert "--set" in str(err.value)


@pytest.mark.parametrize("item", ["learnerlr=1", "learner.lr", "=3", "learner.lr 3"])
def test_override_malformed(item):
    with pytest.raises(ConfigError, match="section.key=value"):
        load_config(overrides=[item])


@pytest.mark.parametrize("item,field", [("learner.lr=-1", "learner.lr"), ("control.window=5", "control.window"),
                                        ("udwer.expert_share=1.0", "udwer.expert_share"),
                                        ("learner.target_tau=1.5", "learner.target_tau"),
                                        ("learner.target_tau=-0.1", "learner.target_tau"),
                                        ("learner.churn_weight=-1", "learner.churn_weight")])
def test_override_out_of_range(item, field):
    with pytest.raises(ConfigError) as err:
        load_config(overrides=[item])
    assert field in str(err.value)


def test_override_out_of_range_with_file_names_file_and_field(tmp_path):
    path = write(tmp_path, "[run]\nseed = 1\n")
    with pytest.raises(ConfigError) as err:
        load_config(path, ["learner.gamma=2.0"])
    assert "learner.gamma" in str(err.value)
    assert str(path) in str(err.value)


def test_a_tolerance_that_would_deadlock_actor_and_learner_is_rejected():
    with pytest.raises(ConfigError, match=r"learner\.tolerance"):
        load_config(None, ["learner.n_step=3", "learner.updates_per_insert=0.25", "learner.tolerance=7"])
    assert load_config(None, ["learner.n_step=3", "learner.updates_per_insert=0.25", "learner.tolerance=8"])


@pytest.mark.parametrize("bad, field", [("imitation.filter_tolerance=-0.1", r"imitation\.filter_tolerance = -0\.1"),
                                        ("imitation.trust_horizon=0", r"imitation\.trust_horizon = 0"),
                                        ("imitation.filter_below=1.5", r"imitation\.filter_below = 1\.5"),
                                        ("imitation.q_filter=1", r"imitation\.q_filter")])
def test_the_q_filter_settings_are_checked(bad, field):
    with pytest.raises(ConfigError, match=field):
        load_config(None, [bad])
    cfg = load_config(None, ["imitation.q_filter=true", "imitation.filter_tolerance=0"])
    assert cfg.imitation.q_filter and cfg.imitation.filter_tolerance == 0


def test_buffer_smaller_than_a_chunk_is_rejected():
    with pytest.raises(ConfigError, match=r"learner\.buffer_size"):
        load_config(None, ["learner.buffer_size=200", "learner.batch_size=32", "learner.learning_starts=100",
                           "transport.chunk_size=256"])


# ---------------------------------------------------------------- documentation, printing, what applies


def section_fields():
    defaults = Config()
    for section in dataclasses.fields(Config):
        for field in dataclasses.fields(getattr(defaults, section.name)):
            yield section.name, field


def test_every_field_of_every_section_is_documented():
    fields = list(section_fields())
    assert len(fields) > 40
    for section, field in fields:
        assert field.metadata.get("doc", "").strip(), f"{section}.{field.name} has no doc"


@pytest.mark.parametrize("overrides", [
    [],
    ["phil.alpha=0.5"],                                     # stored though udwer does not use [phil]
    ["run.algo=phil", "phil.alpha=0.5", "phil.beta_steps=7", "imitation.weight=0"],
    ["run.algo=ddqn", "run.env_id=CartPole-v1", "run.solve_threshold=150", "network.hidden=[32, 16, 8]"],
    ["run.algo=eq5", "learner.lr=3e-05", "control.mode=fixed", "expert.backend=noisy", "run.stop_when_solved=false"],
])
def test_to_toml_loads_back_to_the_same_config(tmp_path, overrides):
    cfg = load_config(overrides=overrides)
    text = to_toml(cfg)
    path = write(tmp_path, text)
    assert load_config(path) == cfg
    for _, field in section_fields():
        assert field.metadata["doc"] in text                # printed beside its value
    assert (cfg == Config()) == (not overrides)             # the overrides did change something


def test_to_toml_marks_the_sections_a_method_does_not_use():
    ddqn = to_toml(load_config(overrides=["run.algo=ddqn"]))
    for section in ("control", "expert", "imitation", "udwer", "phil"):
        assert f"# (not used by method 'ddqn')\n[{section}]" in ddqn
    assert "(not used by method 'ddqn')\n[learner]" not in ddqn
    phil = to_toml(load_config(overrides=["run.algo=phil"]))
    assert "(not used by method 'phil')\n[phil]" not in phil and "(not used by method 'phil')\n[udwer]" in phil


def test_solve_threshold_unset_or_a_float():
    assert Config().run.solve_threshold is None
    cfg = load_config(overrides=["run.solve_threshold=150"])
    assert cfg.run.solve_threshold == 150.0 and isinstance(cfg.run.solve_threshold, float)


def test_a_section_the_method_does_not_use_is_not_validated(tmp_path):
    path = write(tmp_path, "[phil]\nalpha = 5.0\n")
    assert load_config(path).phil.alpha == 5.0              # udwer: [phil] does not apply
    path = write(tmp_path, '[run]\nalgo = "phil"\n\n[phil]\nalpha = 5.0\n', "phil.toml")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    message = str(err.value)
    assert str(path) in message and "phil.alpha" in message and "5.0" in message and "[0, 1]" in message
    assert load_config(overrides=["run.algo=ddqn", "control.window=5", "udwer.expert_share=1.0"])
    with pytest.raises(ConfigError, match=r"control\.window = 5"):
        load_config(overrides=["run.algo=eq5", "control.window=5"])


@pytest.mark.parametrize("overrides,what", [
    (["run.env_id=CartPole-v1"], "expert.backend = 'heuristic'"),
    (["run.env_id=CartPole-v1", "expert.backend=noisy"], "expert.backend = 'noisy'"),
    (["run.env_id=Acrobot-v1", "run.algo=eq5"], "expert.backend = 'heuristic'"),
    (["run.env_id=CartPole-v1", "run.algo=phil"], "expert.backend = 'heuristic'"),
    (["run.env_id=CartPole-v1", "expert.backend=human", "operator.fallback=noisy"], "operator.fallback = 'noisy'"),
])
def test_a_lunar_lander_expert_on_another_env_is_refused(overrides, what):
    with pytest.raises(ConfigError) as err:
        load_config(overrides=overrides)
    message = str(err.value)
    env_id = overrides[0].split("=")[1]
    assert f"run.env_id = '{env_id}'" in message and what in message and "--set" in message


def test_a_person_with_the_agent_as_fallback_guides_any_env_and_guidance_files_must_exist(tmp_path):
    cfg = load_config(overrides=["run.env_id=CartPole-v1", "expert.backend=human"])
    assert (cfg.expert.backend, cfg.operator.fallback) == ("human", "agent")
    with pytest.raises(ConfigError, match=r"operator\.http = '8765': must be HOST:PORT"):
        load_config(overrides=["expert.backend=human", "operator.http='8765'"])
    assert load_config(overrides=["operator.http='8765'"])          # [operator] applies to the human backend only
    (tmp_path / "g.msgpack").write_bytes(b"")
    assert load_config(overrides=[f"run.guidance=['{tmp_path / 'g.msgpack'}']"]).run.guidance == [str(tmp_path / "g.msgpack")]
    with pytest.raises(ConfigError, match=r"run\.guidance = .*no such file: .*missing\.msgpack"):
        load_config(overrides=[f"run.guidance=['{tmp_path / 'missing.msgpack'}']"])


def test_ddqn_runs_on_any_env():
    assert load_config(overrides=["run.env_id=CartPole-v1", "run.algo=ddqn"]).run.env_id == "CartPole-v1"


def test_json_null_unsets_an_optional_field(tmp_path):
    path = write(tmp_path, '{"run": {"solve_threshold": null}}', "run.json")
    assert load_config(path).run.solve_threshold is None


@pytest.mark.parametrize("body,field", [('{"learner": {"lr": null}}', "learner.lr"),
                                        ('{"run": {"algo": "ddqn", "env_id": null}}', "run.env_id")])
def test_json_null_in_a_required_field_is_refused(tmp_path, body, field):
    path = write(tmp_path, body, "run.json")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(path) in str(err.value) and field in str(err.value)


PRESETS = sorted((Path(__file__).parents[1] / "deploy" / "configs").glob("*.toml"))


@pytest.mark.parametrize("preset", PRESETS, ids=lambda p: p.name)
def test_every_shipped_preset_loads(preset):
    """A preset in deploy/configs names only fields that exist, with values that pass their checks, and
    changes some default."""
    assert load_config(preset) != Config()
