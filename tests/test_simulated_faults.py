"""The fault scenarios of tests/test_faults.py, each as a simulated twin on the in-memory bus: the same
roles, killed and restarted, cut off, or behind a router that goes away, at chosen points of the run and on
a virtual clock, so each runs in seconds and repeats exactly: two runs of one seed keep the same books."""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable

import pytest

from deploy.simulate import MemoryRun
from protocol.codec import decode
from protocol.config import load_config
from protocol.memory_bus import Fault, NetworkFaults
from protocol.messages import ActorStatus, Control

pytestmark = pytest.mark.simulation

SIM_RUN = ["network.hidden=[32, 32]", "learner.learning_starts=256", "learner.batch_size=32",
           "learner.weights_every=20", "learner.checkpoint_every=200", "learner.buffer_size=20000",
           "eval.episodes=3", "eval.screen_episodes=0", "eval.every_steps=1000", "run.stop_when_solved=false"]

STOP_STEPS = 12_000
"""A step budget the run of a lost ``stop`` must not reach."""

BOOKS = ("lost", "duplicated", "resends_dropped", "gaps", "resent_chunks", "stored", "sent")


Loss = Callable[[str, bytes], bool]


def run_twice(tmp_path, steps: int, faults: list[tuple], extra: list[str] = (),
              network: NetworkFaults | None = None, fault: Callable[[MemoryRun], Fault] | None = None,
              loss: Callable[[MemoryRun], Loss] | None = None) -> dict:
    """Run the scenario twice on seed 0; assert both runs keep the same books; the first's summary.
    ``faults``: (kind, at env steps, down_s, role); ``fault``: one more, made for the job; ``loss``: a
    chosen loss (:attr:`~protocol.memory_bus.MemoryNetwork.losses`), made for the job."""
    books = []
    for name in ("first", "second"):
        cfg = load_config(None, [*SIM_RUN, f"run.steps={steps}", *extra])
        job = MemoryRun(cfg, name, tmp_path / name, network=network or NetworkFaults())
        for kind, at_steps, down_s, role in faults:
            job.inject(kind, at_steps, down_s, role)
        if fault is not None:
            job.sim.faults.append(fault(job))
        if loss is not None:
            job.network.losses.append(loss(job))
        summary = job.run()
        assert summary["status"] == "ok", summary["failure"]
        books.append(figures(summary, tmp_path / name))
    assert books[0] == books[1]
    return json.loads((tmp_path / "first" / "summary.json").read_text())


def figures(summary: dict, run_dir) -> dict:
    """What must repeat: the transitions' books, restarts, aborted episodes, redone updates, the logs."""
    logs = {f: hashlib.sha256((run_dir / f).read_bytes()).hexdigest() for f in ("evals.jsonl", "episodes.jsonl")}
    return {**{k: summary["transitions"][k] for k in BOOKS}, "restarts": summary["restarts"],
            "aborted": summary["aborted"], "redone_updates": summary["redone_updates"],
            "expert_timeouts": summary["expert_timeouts"], "network": summary["network"],
            "episode_resends_dropped": summary["episode_summaries"]["resends_dropped"], **logs}


def assert_each_finished_episode_logged_once(run_dir, summary: dict) -> None:
    logged = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines()]
    ids = [(e["actor_id"], e["seq"]) for e in logged]
    assert len(set(ids)) == len(ids)
    book = summary["episode_summaries"]
    assert len(ids) == book["finished"] == book["logged"] == summary["episodes"] > 0


def role(summary: dict, name: str, ident: str = "0") -> dict:
    (record,) = [p for p in summary["processes"] if p["role"] == name and p["id"] == ident]
    return record


def test_a_killed_actor_is_restarted_from_its_journal_and_what_it_lost_is_counted(tmp_path):
    summary = run_twice(tmp_path, 4000, [("stop", 1200, 2.0, "actor-0")], ["run.actors=2"])
    assert role(summary, "actor")["restarts"] == 1 and summary["restarts"] == 1
    t = summary["transitions"]
    assert summary["actor_env_steps"] == 4000 == t["stored"] + t["lost"]
    assert t["sent"] == t["stored"] and t["duplicated"] == 0 and t["gaps"] == 0
    assert summary["aborted"] in (0, 1) and t["lost"] <= 2 * summary["aborted"]
    assert_each_finished_episode_logged_once(tmp_path / "first", summary)


@pytest.mark.parametrize("ahead", [None, 1500], ids=["default", "actor-runs-on-while-the-learner-is-down"])
def test_a_killed_learner_is_rebuilt_from_checkpoint_and_log_and_nothing_is_lost(tmp_path, ahead):
    extra = [f"learner.tolerance={ahead}"] if ahead else []
    summary = run_twice(tmp_path, 3000, [("stop", 1500, 3.0, "learner-0")], extra)
    assert role(summary, "learner")["restarts"] == 1
    t = summary["transitions"]
    assert t["stored"] == t["sent"] == summary["env_steps"] == summary["actor_env_steps"] == 3000
    assert t["lost"] == 0 and t["duplicated"] == 0 and t["gaps"] == 0
    assert summary["recovery_problems"] == [] and summary["protocol_errors"] == 0
    assert summary["final_eval"]["episodes"] == 3
    assert_each_finished_episode_logged_once(tmp_path / "first", summary)


def kill_learner_once_the_actors_finished(job: MemoryRun) -> Fault:
    """The learner killed (3 s down) once every training actor has ended and the learner has each one's
    final status: nothing of the actors is left to resend."""
    def due() -> bool:
        learner = job.learner
        actors = [slot for slot in job.sim.slots if slot.name.startswith("actor-")]
        return (learner is not None and all(slot.done for slot in actors)
                and all(s.done for s in learner.roster.status.values())
                and len(learner.roster.status) == job.cfg.logical_actors)

    return Fault("stop", due, 3.0, "learner-0")


def test_a_learner_killed_after_the_actors_finished_still_has_their_books(tmp_path):
    """The actors are gone and will never speak again; the restarted learner counts what they sent from
    their final statuses in its log: sent == stored, nothing lost or doubled."""
    summary = run_twice(tmp_path, 3000, [], ["run.actors=2"], fault=kill_learner_once_the_actors_finished)
    assert role(summary, "learner")["restarts"] == 1
    t = summary["transitions"]
    assert t["sent"] == t["stored"] == summary["env_steps"] == summary["actor_env_steps"] == 3000
    assert t["lost"] == 0 and t["duplicated"] == 0 and t["gaps"] == 0
    stats = json.loads((tmp_path / "first" / "learner_stats.json").read_text())
    assert [actor["done"] for actor in stats["actors"].values()] == [True, True]
    assert summary["recovery_problems"] == [] and summary["final_eval"]["episodes"] == 3
    assert_each_finished_episode_logged_once(tmp_path / "first", summary)


def test_the_steps_a_watching_expert_watched_survive_a_killed_actor_and_a_killed_learner(tmp_path):
    """phil on two actors with 400 steps of budget (200 each, spent part-way through the run): actor 0 is
    killed while its expert still watches it, the learner once the actors have finished. The restarted actor
    counts on from its journal and the learner takes the actors' totals from its log: the person's cost is
    each step the expert was shown, the expert's answers, once, far fewer than the env steps."""
    summary = run_twice(tmp_path, 3000, [("stop", 300, 2.0, "actor-0")],
                        ["run.actors=2", 'run.algo="phil"', "control.expert_budget=400"],
                        fault=kill_learner_once_the_actors_finished)
    assert role(summary, "actor")["restarts"] == 1 and role(summary, "learner")["restarts"] == 1
    assert summary["expert_timeouts"] == 0 and summary["aborted"] == 1
    run = summary["human_cost"]["run"]
    assert run["attended"] == summary["watched"] == summary["expert"]["answers"]
    assert summary["expert_steps"] <= 400 < run["attended"] < summary["actor_env_steps"] == 3000
    episodes = [json.loads(line) for line in (tmp_path / "first" / "episodes.jsonl").read_text().splitlines()]
    assert sum(e["watched"] for e in episodes) < summary["watched"]      # the aborted episode's steps too


def lose_actor_0_s_first_final_status(job: MemoryRun) -> Loss:
    """Actor 0's first status with ``done`` is lost, as a put is while the router is away."""
    lost: list[bytes] = []

    def lose(key: str, payload: bytes) -> bool:
        if key != job.keys.actor_status(0) or lost or not decode(payload, ActorStatus).done:
            return False
        lost.append(payload)
        return True

    return lose


def test_a_lost_final_status_is_resent_until_the_learner_logged_it(tmp_path, caplog):
    """The learner counts what an actor sent from its final status; lost once, it is resent until
    ``Credits.final_status`` (before, the learner waited out the departure grace and counted an older
    status: sent < stored, the actor not done)."""
    summary = run_twice(tmp_path, 3000, [], ["run.actors=2"], loss=lose_actor_0_s_first_final_status)
    assert summary["network"]["dropped"] == 1
    t = summary["transitions"]
    assert t["sent"] == t["stored"] == summary["env_steps"] == summary["actor_env_steps"] == 3000
    assert t["lost"] == 0 and t["duplicated"] == 0 and t["gaps"] == 0
    stats = json.loads((tmp_path / "first" / "learner_stats.json").read_text())
    assert [actor["done"] for actor in stats["actors"].values()] == [True, True]
    assert "final status was never acknowledged" not in caplog.text


def lose_the_first(command: str) -> Callable[[MemoryRun], Loss]:
    """The learner's first ``Control(command)`` is lost, as a put is while the router is away."""
    def for_job(job: MemoryRun) -> Loss:
        lost: list[bytes] = []

        def lose(key: str, payload: bytes) -> bool:
            if key != job.keys.control or lost or decode(payload, Control).command != command:
                return False
            lost.append(payload)
            return True

        return lose

    return for_job


def test_a_lost_shutdown_is_resent_and_every_role_ends_on_its_own(tmp_path, caplog):
    """The evaluator and the expert end only on ``shutdown``; lost once, it is resent until their tokens are
    gone, so none is left for the launcher's SIGTERM (before, a single put: both lingered until it)."""
    caplog.set_level(logging.INFO, logger="learner.service")
    summary = run_twice(tmp_path, 1500, [], loss=lose_the_first("shutdown"))
    assert summary["network"]["dropped"] == 1
    ended = {(p["role"], p["id"]): (p["exit_code"], p["stopped_by"]) for p in summary["processes"]}
    assert ended == {("learner", "0"): (0, None), ("expert", "0"): (0, None), ("evaluator", "eval"): (0, None),
                     ("actor", "0"): (0, None)}
    assert "shutdown: no role(s) left (sent 2 time(s))" in caplog.text


def test_a_lost_stop_is_resent_and_the_actors_end_long_before_their_step_budget(tmp_path, caplog):
    """The episode budget spent, the learner's ``stop`` ends the training actors; lost once, it is resent
    until every actor is done, so they end within a resend of the budget (before, a single put: they ran
    on to ``run.steps``). The virtual clock moves only while every role waits (the whole budget passes in
    well under a second of it), so the resends come after 0.05 s here, not 5 s."""
    caplog.set_level(logging.INFO, logger="learner.service")
    summary = run_twice(tmp_path, STOP_STEPS, [], ["run.actors=2", "run.max_episodes=10", "transport.resend_after_s=0.05"],
                        loss=lose_the_first("stop"))
    assert summary["network"]["dropped"] == 1
    assert 10 <= summary["episodes"] and summary["actor_env_steps"] < STOP_STEPS / 4
    assert "stop: no training actor(s) left (sent 2 time(s))" in caplog.text
    t = summary["transitions"]
    assert t["sent"] == t["stored"] == summary["actor_env_steps"] and t["lost"] == 0 and t["duplicated"] == 0
    ended = {(p["role"], p["id"]): (p["exit_code"], p["stopped_by"]) for p in summary["processes"]}
    assert set(ended.values()) == {(0, None)}


def test_a_killed_expert_is_restarted_and_asked_again(tmp_path):
    summary = run_twice(tmp_path, 3000, [("stop", 600, 5.0, "expert-0")])
    assert role(summary, "expert")["restarts"] == 1
    assert summary["expert_timeouts"] > 0
    assert summary["transitions"]["lost"] == 0 and summary["transitions"]["stored"] == 3000
    answers_after = summary["expert"]["answers"]
    assert answers_after > 0


@pytest.mark.parametrize("algo", ["udwer", "ddqn"])
def test_a_router_outage_loses_nothing(tmp_path, algo):
    summary = run_twice(tmp_path, 3000, [("router", 1200, 2.0, "")], ["run.actors=2", f'run.algo="{algo}"'])
    t = summary["transitions"]
    assert t["stored"] == t["sent"] == summary["env_steps"] == summary["actor_env_steps"] == 3000
    assert t["lost"] == 0 and t["duplicated"] == 0 and t["gaps"] == 0
    assert summary["protocol_errors"] == 0 and summary["final_eval"]["episodes"] == 3
    assert_each_finished_episode_logged_once(tmp_path / "first", summary)


@pytest.mark.parametrize("victim", ["learner-0", "actor-0", "evaluator-eval"])
def test_a_partitioned_role_catches_up_once_the_network_heals(tmp_path, victim):
    """Cut off for 10 s (less than transport.departure_grace_s): whatever went unacknowledged meanwhile is
    resent, nothing is lost or stored twice."""
    summary = run_twice(tmp_path, 3000, [("partition", 1200, 10.0, victim)])
    t = summary["transitions"]
    assert t["stored"] == t["sent"] == summary["actor_env_steps"] == 3000 and t["lost"] == 0
    assert t["duplicated"] == 0 and t["gaps"] == 0 and summary["final_eval"]["episodes"] == 3
    assert_each_finished_episode_logged_once(tmp_path / "first", summary)


def test_a_network_that_delays_drops_and_duplicates_loses_and_doubles_nothing(tmp_path):
    """Every message may be late (so out of order), lost or doubled; the resends and the ledgers make the
    books whole, and the same seed draws the same faults."""
    summary = run_twice(tmp_path, 3000, [], ["transport.resend_after_s=1.0"],
                        NetworkFaults(delay_s=0.05, drop=0.05, duplicate=0.05))
    t = summary["transitions"]
    assert summary["network"]["dropped"] > 0 and summary["network"]["duplicated"] > 0
    assert t["stored"] == t["sent"] == summary["actor_env_steps"] == 3000 and t["lost"] == 0
    assert t["duplicated"] == 0 and t["resends_dropped"] > 0
    assert_each_finished_episode_logged_once(tmp_path / "first", summary)


def test_a_killed_evaluator_s_successor_delivers_what_it_left_and_each_evaluation_is_logged_once(tmp_path):
    """An evaluation every 250 env steps keeps the evaluator busy; killed mid-run, its successor sends the
    result it left pending from its journal, and evals.jsonl holds each evaluation once. The successor
    knows the best weights its predecessor evaluated: the final evaluation plays those the learner kept."""
    summary = run_twice(tmp_path, 3000, [("stop", 1200, 2.0, "evaluator-eval")], ["eval.every_steps=250"])
    assert role(summary, "evaluator", "eval")["restarts"] == 1
    logged = [(e["weight_version"], e["episodes"], e["final"])
              for e in map(json.loads, (tmp_path / "first" / "evals.jsonl").read_text().splitlines())]
    assert len(logged) == len(set(logged)) == summary["eval_results"]["logged"] and logged[-1][2]
    assert summary["transitions"]["lost"] == 0 and summary["final_eval"]["episodes"] == 3
    assert summary["final_eval"]["weight_version"] == summary["best_eval"]["weight_version"]
