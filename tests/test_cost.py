"""A person's cost: handovers and steps watched counted by the actor, flown / handovers / attended over the
run and to the solve as the summary reports them, and an expert budget given in seconds of flying."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from actors.core import ActorCore
from deploy.report import by_algo, find_runs, report_markdown
from deploy.simulate import MemoryRun
from deploy.summary import cost_rows, human_cost
from expert_service import lunar_lander
from learner.network import QNetwork
from protocol import cost
from protocol.config import ConfigError, load_config
from protocol.envs import make_env
from protocol.messages import InterventionReply, InterventionRequest, PolicyWeights

FLOWN_STEPS = ({*range(0, 10), *range(20, 30), 50}, set(range(5)))
"""Per episode, the steps the scripted expert flies: episode 0 also flies from step 60 to its end."""


def scripted_actor(*overrides: str, person: frozenset = frozenset()) -> ActorCore:
    """An actor asked at every step (λ = 0) whose expert takes the steps of ``FLOWN_STEPS``, flying them
    as the heuristic pilot (so that the episodes end); a person (source ``human``) flies the (episode, step)
    of ``person``, the heuristic the others."""
    pilot = lunar_lander.heuristic_pilot("LunarLander-v3")

    def ask(request: InterventionRequest) -> InterventionReply:
        flies = request.step in FLOWN_STEPS[request.episode] or (request.episode == 0 and request.step >= 60)
        source = "human" if (request.episode, request.step) in person else "heuristic"
        return InterventionReply(action=pilot(request.obs), intervene=flies, expert_id="script", source=source)

    cfg = load_config(overrides=["network.hidden=[16]", "control.mode=fixed", "control.threshold=0",
                                 "control.expert_budget=100000", *overrides])
    core = ActorCore(cfg, 0, 8, 4, ask)
    torch.manual_seed(0)
    core.set_weights(PolicyWeights(version=1, env_steps=0, updates=0, dropout=0.1,
                                   params=QNetwork(8, 4, [16], 0.1).export(), final=False))
    return core


def play(core: ActorCore, episodes: int) -> list:
    env = make_env("LunarLander-v3")
    summaries = []
    obs, _ = env.reset(seed=3)
    while len(summaries) < episodes:
        decision = core.select(obs)
        next_obs, reward, terminated, truncated, _ = env.step(decision.action)
        _, summary = core.observe(obs, decision, float(reward), next_obs, terminated, truncated)
        obs = next_obs
        if summary is not None:
            summaries.append(summary)
            obs, _ = env.reset()
    env.close()
    return summaries


def test_the_actor_counts_each_run_of_expert_steps_in_an_episode_as_one_handover():
    """Episode 0: steps 0-9, 20-29, 50 and 60 to the end (4 handovers); episode 1 starts with the expert
    again at step 0 (steps 0-4): a new episode is a new handover even though the expert flew the last step."""
    core = scripted_actor()
    first, second = play(core, 2)
    assert (first.handovers, first.expert_steps) == (4, 21 + first.length - 60)
    assert (second.handovers, second.expert_steps) == (1, 5)
    assert first.gaps.tolist() == [10, 20, 9] and second.gaps.tolist() == []
    assert core.handovers == 5 and core.expert_steps == first.expert_steps + second.expert_steps


def test_the_actor_counts_a_persons_steps_and_handovers_apart_from_a_programs():
    """The person flies steps 5-9 and 20-24 of episode 0 and step 0 of episode 1, the heuristic the other
    expert steps: the person's runs are 3 handovers (5-9, 20-24, and a new episode's step 0), though the
    heuristic flew on before and after each of them. Between the first two the person was away 10 steps
    (10-19)."""
    person = frozenset({*((0, t) for t in (*range(5, 10), *range(20, 25))), (1, 0)})
    core = scripted_actor(person=person)
    first, second = play(core, 2)
    assert (core.person_steps, core.person_handovers) == (11, 3) and core.handovers == 5
    assert first.person_gaps.tolist() == [10] and second.person_gaps.tolist() == []
    assert first.gaps.tolist() == [10, 20, 9]


@pytest.mark.parametrize("budget, watched", [(15, 25), (100_000, None)])
def test_a_watching_expert_is_counted_as_watching_each_step_until_the_actors_budget_share_is_spent(budget, watched):
    """phil's expert is shown every step and takes those of ``FLOWN_STEPS``: with a budget of 15 it has flown
    steps 0-9 and 20-24 of episode 0 when the share is spent, so steps 0-24 were watched and none after; with a
    budget it never spends, every step of both episodes."""
    core = scripted_actor("run.algo=phil", f"control.expert_budget={budget}")
    first, second = play(core, 2)
    if watched is None:
        assert (first.watched, second.watched) == (first.length, second.length) and core.watched == core.steps
    else:
        assert (first.watched, first.expert_steps, first.handovers) == (watched, 15, 2)
        assert (second.watched, second.expert_steps) == (0, 0) and core.watched == watched < core.steps


def test_an_actor_the_agent_hands_over_counts_the_steps_it_asked_about_as_watched():
    """udwer asks at b >= λ (λ = 0: every step); the scripted expert takes only some: every asked step was
    one the expert saw, though robot-gated the person's cost is not counted from it."""
    core = scripted_actor()
    first, _ = play(core, 2)
    assert first.watched == first.length and core.watched == core.steps > core.expert_steps


def test_the_expert_budget_is_shared_out_to_the_last_step():
    cfg = load_config(overrides=["control.expert_budget=1000", "run.actors=1", "actor.envs=3"])
    shares = [cfg.expert_budget_share(i) for i in range(3)]
    assert shares == [334, 333, 333] and [ActorCore(cfg, i, 8, 4, None).control.budget for i in range(3)] == shares


@pytest.mark.parametrize("algo", ["hgdagger", "phil", "thrifty"])
def test_the_expert_budget_bounds_the_steps_flown_of_a_watching_method_as_of_one_the_agent_asks(tmp_path, algo):
    """On the memory bus, three envs share a budget of 61 steps (21, 20, 20): every one is flown, not one
    more, and the summary says so; the expert answered more requests than it took over (it watched)."""
    cfg = load_config(None, [f"run.algo={algo}", "network.hidden=[32, 32]", "run.steps=600", "actor.envs=3",
                             "run.stop_when_solved=false", "learner.learning_starts=128", "learner.batch_size=32",
                             "learner.updates_per_insert=1", "eval.every_steps=100000", "eval.episodes=1",
                             "eval.screen_episodes=0", "control.expert_budget=61", "control.rate_start=1.0",
                             "control.rate_end=1.0"])
    summary = MemoryRun(cfg, algo, tmp_path / algo).run()
    assert summary["status"] == "ok" and summary["expert_timeouts"] == 0
    h = summary["human_cost"]
    assert h["run"]["flown"] == summary["expert_steps"] == h["expert_budget"]["steps"] == 61
    assert summary["expert"]["answers"] > 61 if cfg.method.query == "watch" else summary["expert"]["answers"] == 61
    assert summary["watched"] == summary["expert"]["answers"]


@pytest.mark.parametrize("budget", [61, 7_500])
def test_a_watching_method_costs_the_steps_its_expert_watched_over_the_bus(tmp_path, budget):
    """On the memory bus, phil on three envs: each env's actor asks its expert at every step until its share of
    the budget is spent, and the cost counts those steps, each one the expert answered: with 61 steps of budget
    far fewer than the 1,200 env steps, over the run and to the solve alike; with 7,500, never spent, every env
    step. The episodes' counts cross the bus into episodes.jsonl and add up to at most the actors' totals."""
    cfg = load_config(None, ["run.algo=phil", "network.hidden=[32, 32]", "run.steps=1200", "actor.envs=3",
                             "run.stop_when_solved=false", "learner.learning_starts=256", "learner.batch_size=32",
                             "learner.updates_per_insert=1", "eval.every_steps=100000", "eval.episodes=1",
                             "eval.screen_episodes=0", f"control.expert_budget={budget}"])
    summary = MemoryRun(cfg, "phil", tmp_path / "phil").run()
    assert summary["status"] == "ok" and summary["expert_timeouts"] == 0
    run = summary["human_cost"]["run"]
    assert run["attended"] == summary["watched"] == summary["expert"]["answers"]
    assert run["attended_s"] == round(run["attended"] / 50, 1)
    episodes = [json.loads(line) for line in (tmp_path / "phil" / "episodes.jsonl").read_text().splitlines()]
    assert episodes and all(e["expert_steps"] <= e["watched"] <= e["length"] for e in episodes)
    assert sum(e["watched"] for e in episodes) <= summary["watched"]
    if budget == 61:
        assert run["flown"] == 61 < run["attended"] < summary["env_steps"] == 1200
        assert episodes[-1]["watched"] == 0
    else:
        assert run["attended"] == summary["env_steps"] == 1200 and run["flown"] < 1200
        assert all(e["watched"] == e["length"] for e in episodes)


def episode_records(summaries, env_steps_when_logged):
    return [{"expert_steps": s.expert_steps, "handovers": s.handovers, "watched": s.watched, "gaps": s.gaps.tolist(),
             "learner_env_steps": at}
            for s, at in zip(summaries, env_steps_when_logged)]


def test_the_summary_counts_flown_handovers_and_attended_over_the_run_and_to_the_solve():
    """Episode 0's handovers after its first came 10, 20 and 9 agent steps after the one before: each of
    them costs that much of the 50-step reaction allowance; the first handovers of the two episodes the
    whole allowance."""
    core = scripted_actor()
    first, second = play(core, 2)
    episodes = episode_records([first, second], [first.length, first.length + second.length + 600])
    flown = first.expert_steps + second.expert_steps
    env_steps = first.length + second.length + 1000      # the run went on past the two episodes
    stats = {"env_steps": env_steps, "expert_steps": flown, "handovers": core.handovers, "watched": core.watched,
             "solved_at_env_steps": first.length + 500}
    no_person = {"human_answers": 0, "response_latency_ms": {}}
    h = human_cost(core.cfg, stats, no_person, episodes, render_fps=50.0)
    assert (h["gate"], h["pace_hz"], h["reaction_s"]) == ("robot", 50.0, 1.0)
    assert h["run"] == {"env_steps": env_steps, "flown": flown, "handovers": 5, "mean_handover_steps": round(flown / 5, 2),
                        "attended": flown + 2 * 50 + 39, "flown_s": round(flown / 50, 1),
                        "attended_s": round((flown + 139) / 50, 1)}
    solve = h["to_solve"]                       # only the first episode had arrived by the solving env steps
    assert (solve["env_steps"], solve["flown"], solve["handovers"], solve["attended"]) == (
        first.length + 500, first.expert_steps, 4, first.expert_steps + 50 + 39)
    assert h["expert_budget"] == {"given": 100000, "steps": 100000, "seconds": 2000.0}
    rows = dict(cost_rows({"human_cost": h}))
    assert rows["person's cost"] == (f"flown {flown:,} steps ({flown / 50:.0f} s) in 5 handovers (mean {flown / 5:.1f} "
                                     f"steps); attended {flown + 139:,} steps ({(flown + 139) / 50:.0f} s)")
    assert ("robot-gated: flown + 1 s reaction per handover, default (no person answered), less where a handover came "
            "sooner after the last") in rows["  attended is"]

    person = {"human_answers": 12, "response_latency_ms": {"p50": 400.0, "p99": 900.0}}
    human_cfg = load_config(overrides=["expert.backend=human", "operator.pace_hz=20"])
    h = human_cost(human_cfg, {**stats, "solved_at_env_steps": None}, person, episodes, render_fps=50.0)
    assert (h["pace_hz"], h["reaction_s"], h["reaction_from"]) == (20.0, 0.4, "the page's response latency p50")
    assert h["run"]["attended"] == flown + 2 * 8 + 8 + 8 + 8 and h["to_solve"] is None    # R = 0.4 s at 20 Hz
    assert dict(cost_rows({"human_cost": h}))["  to solve"] == "not solved"


def test_a_human_gated_method_costs_the_steps_watched_and_one_without_an_expert_nothing():
    """phil's actors watched 2,400 of the run's 3,000 env steps (then their budget shares were spent), 1,500
    of them in the episodes received by the solve at 2,000."""
    stats = {"env_steps": 3000, "expert_steps": 120, "handovers": 9, "watched": 2400, "solved_at_env_steps": 2000}
    episodes = [{"expert_steps": 100, "handovers": 7, "watched": 1500, "gaps": [5] * 6, "learner_env_steps": 1900},
                {"expert_steps": 20, "handovers": 2, "watched": 900, "gaps": [30], "learner_env_steps": 2900}]
    none = {"human_answers": 0, "response_latency_ms": {}}
    h = human_cost(load_config(overrides=["run.algo=phil"]), stats, none, episodes, 50.0)
    assert h["gate"] == "human" and (h["run"]["attended"], h["run"]["attended_s"]) == (2400, 48.0)
    assert (h["to_solve"]["attended"], h["to_solve"]["flown"], h["to_solve"]["handovers"]) == (1500, 100, 7)
    assert "the steps the expert watched" in dict(cost_rows({"human_cost": h}))["  attended is"]
    never_spent = human_cost(load_config(overrides=["run.algo=hgdagger"]), {**stats, "watched": 3000}, none, [], 50.0)
    assert never_spent["run"]["attended"] == 3000
    h = human_cost(load_config(overrides=["run.algo=ddqn"]), {**stats, "expert_steps": 0, "handovers": 0, "watched": 0},
                   none, [], 50.0)
    assert h["run"]["attended"] == 0 and cost_rows({"human_cost": h}) == []


@pytest.mark.parametrize("given, pace, steps", [("20s", 0, 1000), ("20 s", 20, 400), ("1.5s", 0, 75), (300, 0, 300)])
def test_the_expert_budget_may_be_given_in_seconds_of_flying_at_the_runs_pace(given, pace, steps):
    value = f'"{given}"' if isinstance(given, str) else str(given)
    cfg = load_config(overrides=[f"control.expert_budget={value}", f"operator.pace_hz={pace}"])
    assert cfg.control.expert_budget == given and cfg.expert_budget_steps() == steps
    assert ActorCore(cfg, 0, 8, 4, None).control.budget == steps


def test_a_budget_in_seconds_is_shared_by_the_actors_like_one_in_steps():
    cfg = load_config(overrides=['control.expert_budget="20s"', "run.actors=2", "actor.envs=2"])
    assert ActorCore(cfg, 3, 8, 4, None).control.budget == 250


@pytest.mark.parametrize("value, problem", [('"20m"', 'seconds of flying such as "20s"'), ("-5", ">= 0 steps"),
                                            ("2.5", "expected int or str, got 2.5")])
def test_a_bad_expert_budget_is_refused_naming_field_value_and_source(tmp_path, value, problem):
    path = tmp_path / "run.toml"
    path.write_text(f"[control]\nexpert_budget = {value}\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    message = str(err.value)
    assert str(path) in message and "control.expert_budget" in message and problem in message


def test_cost_rounds_the_reaction_allowance_to_whole_steps_and_knows_its_gates():
    assert cost.cost("robot", 1000, 100, 3, 12.4, watched=103).attended == 137
    assert cost.cost("robot", 1000, 200, 150, 50.0, watched=200).attended == 1000     # at most the steps there were
    assert cost.cost("robot", 1000, 100, 3, 12.4, watched=103, gaps=[5, 30]).attended == 130     # 100 + 5 + 12.4 + 12.4
    assert cost.cost("robot", 1000, 100, 3, 50.0, watched=103, gaps=[1, 1, 1]).attended == 103
    assert cost.cost("demo", 1000, 100, 3, 50.0, watched=100, gaps=[1, 1]).attended == 250     # the env waits at each
    with pytest.raises(ValueError, match="3 gaps for 2 handovers"):
        cost.cost("robot", 1000, 100, 2, 50.0, watched=103, gaps=[1, 1, 1])
    assert cost.cost("robot", 1000, 0, 0, 50.0, watched=0).mean_handover is None
    assert cost.cost("human", 1000, 40, 6, 50.0, watched=300).attended == 300     # the budget spent at step 300
    assert cost.cost("human", 1000, 40, 6, 50.0, watched=1200).attended == 1000   # transitions lost: the steps there were
    with pytest.raises(ValueError, match="unknown gate"):
        cost.cost("both", 1, 1, 1, 1.0, watched=1)
    assert np.isclose(cost.budget_steps("0.5s", 50.0), 25)


def test_the_report_shows_each_methods_cost_to_the_solve_per_seed_and_over_the_run(tmp_path):
    def run(name, algo, seed, gate, solve):
        path = tmp_path / name
        path.mkdir()
        cost_of = lambda flown, handovers, attended: {  # noqa: E731
            "env_steps": 5000, "flown": flown, "handovers": handovers, "mean_handover_steps": flown / handovers,
            "attended": attended, "flown_s": flown / 50, "attended_s": attended / 50}
        summary = {"status": "ok", "config": {"run": {"algo": algo, "seed": seed}}, "solved_at_env_steps": 4000,
                   "final_eval": None, "expert_share": 0.1, "wall_seconds": 1.0,
                   "human_cost": {"gate": gate, "run": cost_of(600, 20, 1600),
                                  "to_solve": cost_of(*solve) if solve else None}}
        (path / "summary.json").write_text(json.dumps(summary))
        (path / "episodes.jsonl").write_text("")

    run("u0", "udwer", 0, "robot", (400, 10, 900))
    run("u1", "udwer", 1, "robot", (500, 20, 1500))
    run("u2", "udwer", 2, "robot", None)
    run("p0", "phil", 0, "human", (300, 6, 4000))
    report = report_markdown(by_algo(find_runs([tmp_path])), [])
    table = report.split("## A person's cost", 1)[1].split("\n\n", 3)[2]
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.strip("|").split("|")] for line in table.splitlines()[2:]}
    assert rows["udwer"][1:] == ["robot", "400, 500, -", "500", "10 (40), 20 (25), -", "18.0, 30.0, -", "30",
                                 "600 / 20 / 32"]
    assert rows["phil"][1:] == ["human", "300", "300", "6 (50)", "80.0", "80", "600 / 20 / 32"]


def test_a_demonstration_costs_its_steps_and_a_reaction_per_episode_without_the_cap():
    """bc's person flies 1,000 steps in 4 episodes: attended 1,000 + 4 × 50 steps, more than the run's steps."""
    h = human_cost(load_config(overrides=["run.algo=bc"]),
                   {"env_steps": 1000, "expert_steps": 1000, "handovers": 4, "watched": 1000},
                   {"human_answers": 0, "response_latency_ms": {}}, [], 50.0)
    assert h["gate"] == "demo" and (h["run"]["attended"], h["run"]["attended_s"]) == (1200, 24.0)
