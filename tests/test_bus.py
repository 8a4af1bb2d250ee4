"""In-process Zenoh on loopback: the roles' objects wired over a real router session, one run id per test."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
import types

import numpy as np
import pytest
import torch
import zenoh
from gymnasium.envs.box2d.lunar_lander import heuristic

from actors.eval_delivery import ResultSender
from actors.expert_client import ExpertClient
from actors.runner import TrainingActor
from expert_service.backends import HeuristicExpert
from expert_service.dataset import AnswerRecorder, load_dataset
from expert_service.service import ExpertService
from learner.service import Learner
from protocol.bus import Refused
from protocol.codec import encode
from protocol.config import load_config
from protocol.guard import DEATHS, THREAD_DIED_EXIT, OnDeath, exit_role
from protocol.keys import Keys
from protocol.messages import EvalResult, InterventionRequest, TransitionChunk
from protocol.transport import ZenohBus, session_config, wait_alive

OBS = np.array([0.1, 1.2, -0.3, -0.5, 0.05, 0.0, 0.0, 0.0], np.float32)


def chunk(actor_id: int, obs_dim: int, rows: int = 4) -> TransitionChunk:
    """A well-formed chunk with seq 0 (which a real actor 0 would send too)."""
    zeros = np.zeros(rows, np.float32)
    return TransitionChunk(actor_id=actor_id, seq=0, obs=np.zeros((rows, obs_dim), np.float32),
                           action=np.zeros(rows, np.int64), reward=zeros, next_obs=np.zeros((rows, obs_dim), np.float32),
                           terminated=np.zeros(rows, bool), truncated=np.zeros(rows, bool), discount=zeros + 0.99,
                           b=zeros, source=np.zeros(rows, np.int8), agent_action=np.zeros(rows, np.int64),
                           policy_version=np.zeros(rows, np.int64), episode=np.zeros(rows, np.int64))


@pytest.fixture
def bus(endpoint):
    """A router and a factory of client endpoints (a :class:`ZenohBus` each) connected to it; everything
    closed afterwards."""
    sessions = [zenoh.open(session_config("router", listen=[endpoint]))]
    buses: list[ZenohBus] = []

    def client(on_death: OnDeath = exit_role) -> ZenohBus:
        sessions.append(zenoh.open(session_config("client", connect=[endpoint])))
        buses.append(ZenohBus(sessions[-1], on_death=on_death))
        return buses[-1]

    yield client
    for endpoint_bus in reversed(buses):
        endpoint_bus.close()
    for session in reversed(sessions):
        session.close()


def test_query_without_expert_falls_back_within_timeout(bus, run_id):
    client = ExpertClient(bus(), Keys(run_id).expert_act, timeout_s=0.3, n_actions=4)
    start = time.monotonic()
    assert client.ask(InterventionRequest(actor_id=0, episode=0, step=0, obs=OBS, agent_action=2, b=1.0, lam=0.5,
                                           held=False, n_actions=4)) is None
    assert time.monotonic() - start < 1.5
    assert client.timeouts == 1


def test_expert_answers_with_the_heuristic_and_records(bus, run_id, tmp_path):
    keys = Keys(run_id)
    expert_session, actor_session = bus(), bus()
    recorder_path = tmp_path / "expert" / "0.msgpack"
    service = ExpertService(expert_session, keys, HeuristicExpert("LunarLander-v3"), "0", AnswerRecorder(recorder_path))
    assert wait_alive(actor_session.session, keys.alive("expert", "0"), timeout=10)
    client = ExpertClient(actor_session, keys.expert_act, timeout_s=2.0, n_actions=4)
    expected = heuristic(types.SimpleNamespace(unwrapped=types.SimpleNamespace(continuous=False)), OBS)
    reply = client.ask(InterventionRequest(actor_id=3, episode=7, step=11, obs=OBS, agent_action=0, b=0.5, lam=0.25,
                                           held=False, n_actions=4))
    assert (reply.action, reply.intervene, reply.source, reply.hold, reply.wait) == (expected, True, "heuristic", False, False)
    service.close()
    data = load_dataset(recorder_path)
    assert len(data) == 1 and data.actor_id[0] == 3 and data.step[0] == 11 and data.action[0] == expected
    np.testing.assert_array_equal(data.obs[0], OBS)


def test_a_query_still_running_when_the_expert_closes_is_refused_not_written_to_the_closed_file(bus, run_id, tmp_path):
    """SIGTERM closes the expert while Zenoh may still run a query's callback (undeclaring does not wait for
    it); that query must get an error reply: a write to the closed answer file killed the role (exit 70)."""
    keys = Keys(run_id)
    service = ExpertService(bus(), keys, HeuristicExpert("LunarLander-v3"), "0", AnswerRecorder(tmp_path / "0.msgpack"))
    service.close()
    request = InterventionRequest(actor_id=0, episode=0, step=0, obs=OBS, agent_action=0, b=0.5, lam=0.25, held=False,
                                  n_actions=4)
    with pytest.raises(Refused, match="shutting down"):
        service._answer(keys.expert_act, encode(request))
    assert service.answers == 0 and len(load_dataset(tmp_path / "0.msgpack")) == 0


def test_a_bad_request_gets_an_error_reply_not_a_crash(bus, run_id):
    keys = Keys(run_id)
    service = ExpertService(bus(), keys, HeuristicExpert("LunarLander-v3"), "0", None)
    other = bus().session
    assert wait_alive(other, keys.alive("expert", "0"), timeout=10)
    replies = list(other.get(keys.expert_act, payload=b"\x93garbage", timeout=2.0))
    assert [r.ok for r in replies] == [None], [(r.ok, r.err and r.err.payload.to_string()) for r in replies]
    assert "protocol error" in replies[0].err.payload.to_string()
    assert service.protocol_errors == 1
    service.close()


def test_an_expert_whose_backend_raises_fails_its_role_and_the_asker_falls_back(bus, run_id, monkeypatch):
    """The backend runs on Zenoh's callback thread: its exception is counted and fails the expert's role
    (``on_death``; by default its process exits 70), and the query is dropped unanswered."""
    def broken(self, request):
        raise RuntimeError("backend broke")

    monkeypatch.setattr(HeuristicExpert, "act", broken)
    keys, deaths = Keys(run_id), []
    before = DEATHS[keys.expert_act]
    service = ExpertService(bus(on_death=deaths.append), keys, HeuristicExpert("LunarLander-v3"), "0", None)
    actor_bus = bus()
    assert wait_alive(actor_bus.session, keys.alive("expert", "0"), timeout=10)
    client = ExpertClient(actor_bus, keys.expert_act, timeout_s=2.0, n_actions=4)
    assert client.ask(InterventionRequest(actor_id=0, episode=0, step=0, obs=OBS, agent_action=2, b=1.0, lam=0.5,
                                          held=False, n_actions=4)) is None
    assert deaths == [f"queryable {keys.expert_act} died: RuntimeError: backend broke"]
    assert DEATHS[keys.expert_act] == before + 1 and service.answers == 0
    service.close()


def test_a_bus_handler_that_raises_ends_its_process_with_the_thread_died_code(endpoint):
    script = ("import time\nimport zenoh\nfrom protocol.transport import ZenohBus, session_config\n"
              f"session = zenoh.open(session_config('peer', listen=['{endpoint}']))\n"
              "bus = ZenohBus(session)\nbus.subscribe('k', lambda key, payload: 1 / 0)\n"
              "bus.put('k', b'x')\ntime.sleep(30)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == THREAD_DIED_EXIT, done.stderr
    assert "subscriber k died" in done.stderr and "ZeroDivisionError" in done.stderr


@pytest.mark.system
@pytest.mark.parametrize("envs", [1, 3])
def test_actor_expert_learner_over_the_bus(bus, run_id, tmp_path, envs):
    """With ``envs`` = 3 the one actor process is three logical actors to the learner, each with its books."""
    cfg = load_config(None, ["run.steps=800", "learner.learning_starts=200", "learner.batch_size=32",
                             "learner.weights_every=10", "network.hidden=[32, 32]", "transport.chunk_size=32",
                             f"actor.envs={envs}"])
    keys = Keys(run_id)
    stop = threading.Event()
    learner = Learner(cfg, bus(), keys, tmp_path / "run", stop)
    expert = ExpertService(bus(), keys, HeuristicExpert(cfg.run.env_id), "0", None)
    actor_session = bus()
    actor_session.put(keys.transitions(0), b"not a message")
    actor_session.put(keys.transitions(0), encode(chunk(actor_id=0, obs_dim=5)))
    actor_session.put(keys.transitions(1), encode(chunk(actor_id=0, obs_dim=8)))
    actor = TrainingActor(cfg, actor_session, keys, 0, stop)
    learner_thread = threading.Thread(target=learner.run)
    learner_thread.start()
    try:
        actor.run()
        learner_thread.join(timeout=120)
        assert not learner_thread.is_alive()
    finally:
        stop.set()
        learner_thread.join(timeout=30)
        actor.close()
        expert.close()
        learner.close()
    stats = learner.stats(final=True)
    assert stats["transitions"] == {"sent": 800, "stored": 800, "lost": 0, "duplicated": 0, "gaps": 0,
                                    "resent_chunks": 0, "resends_dropped": 0, "inbox_dropped_chunks": 0}
    expert_steps = sum(lane.core.expert_steps for lane in actor.lanes)
    assert stats["expert_steps"] == expert_steps == stats["steps_by_source"]["heuristic"] > 0
    assert expert.answers >= expert_steps
    assert stats["learner_updates"] > 0 and stats["weight_version"] > 1
    assert stats["learner_protocol_errors"] == 3
    assert [lane.core.steps for lane in actor.lanes] == [800 // envs + (i < 800 % envs) for i in range(envs)]
    assert all(lane.core.weight_versions > 1 for lane in actor.lanes)
    assert set(stats["actors"]) == {str(i) for i in range(envs)} and all(a["done"] for a in stats["actors"].values())


@pytest.mark.system
def test_nothing_lost_across_a_router_restart(endpoint, run_id, tmp_path):
    """Puts during the outage vanish silently; the actor resends unacked chunks, the learner dedups."""
    cfg = load_config(None, ["run.steps=3000", "learner.learning_starts=200", "learner.batch_size=32",
                             "learner.weights_every=10", "network.hidden=[32, 32]", "transport.chunk_size=32",
                             "transport.resend_after_s=0.5"])
    keys = Keys(run_id)
    router = zenoh.open(session_config("router", listen=[endpoint]))
    clients = [zenoh.open(session_config("client", connect=[endpoint])) for _ in range(3)]
    stop = threading.Event()
    buses = [ZenohBus(session) for session in clients]
    learner = Learner(cfg, buses[0], keys, tmp_path / "run", stop)
    expert = ExpertService(buses[1], keys, HeuristicExpert(cfg.run.env_id), "0", None)
    actor = TrainingActor(cfg, buses[2], keys, 0, stop)
    threads = [threading.Thread(target=learner.run), threading.Thread(target=actor.run)]
    try:
        for thread in threads:
            thread.start()
        deadline = time.monotonic() + 120
        while learner.core.replay.inserted < 800 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert learner.core.replay.inserted >= 800
        router.close()
        time.sleep(1.5)
        router = zenoh.open(session_config("router", listen=[endpoint]))
        for thread in threads:
            thread.join(timeout=180)
        assert not any(thread.is_alive() for thread in threads)
    finally:
        stop.set()
        for thread in threads:
            thread.join(timeout=30)
        actor.close()
        expert.close()
        learner.close()
        for endpoint_bus in buses:
            endpoint_bus.close()
        for session in clients:
            session.close()
        router.close()
    stats = learner.stats()
    t = stats["transitions"]
    assert t["sent"] == t["stored"] == 3000
    assert t["lost"] == 0 and t["gaps"] == 0
    assert stats["actors"]["0"]["done"]


def delivered(learner: Learner, sender: ResultSender, timeout: float = 60.0) -> bool:
    """Step the learner's side (what it received) until ``sender`` says its result is acknowledged, as the
    two processes would; whether the acknowledgement said "logged already"."""
    identity = sender.identity
    deadline = time.monotonic() + timeout
    while not sender.delivered():
        assert time.monotonic() < deadline, f"{identity} never acknowledged"
        learner.inbox.drain(learner.handle)
        time.sleep(0.02)
    return identity in sender.duplicates


def evaluation(version: int, returns: float, episodes: int, final: bool = False) -> EvalResult:
    return EvalResult(weight_version=version, env_steps=5000, returns=np.full(episodes, returns, np.float32),
                      outcomes={"success": float(episodes)}, final=final)


def logged_evals(run_dir) -> list[tuple]:
    lines = (run_dir / "evals.jsonl").read_text().splitlines()
    return [(r["weight_version"], r["episodes"], r["final"]) for r in map(json.loads, lines)]


def test_the_weights_that_solved_are_kept(bus, run_id, tmp_path):
    """Training goes on after the solving evaluation, so the learner saves that evaluation's weights."""
    from learner.durable import read_checkpoint

    cfg = load_config(None, ["network.hidden=[16, 16]", "run.stop_when_solved=false"])
    keys, stop = Keys(run_id), threading.Event()
    learner = Learner(cfg, bus(), keys, tmp_path / "run", stop)
    sender = ResultSender(bus(), keys, 5.0, None)
    try:
        assert cfg.run.algo == "udwer" and learner.core.ddqn.margin_weight == cfg.imitation.weight > 0
        initial = learner.core.ddqn.online.export()
        with torch.no_grad():
            for param in learner.core.ddqn.online.parameters():
                param.add_(1.0)
        assert not np.array_equal(learner.core.ddqn.online.export()[0], initial[0])
        sender.send(evaluation(0, 250.0, 10))
        delivered(learner, sender)
        assert learner.books.progress.solved_at is None
        sender.send(evaluation(0, 230.0, 100))
        delivered(learner, sender)
        assert learner.books.progress.solved_at == 5000
        saved = read_checkpoint(tmp_path / "run" / "checkpoints" / "solved.ckpt")
        assert len(saved["params"]) == len(initial)
        for got, want in zip(saved["params"], initial):
            np.testing.assert_array_equal(got, want)
        assert saved["eval"]["mean_return"] == 230.0
        assert learner.stats()["solved_checkpoint"].endswith("solved.ckpt")
    finally:
        learner.close()


def test_an_evaluation_is_acknowledged_once_logged_and_logged_once(bus, run_id, tmp_path):
    """Acknowledged only when in evals.jsonl; a resend, also to a restarted learner, is acknowledged but not
    logged again; a result a dead evaluator left pending is delivered by the next one; garbage gets no reply."""
    cfg = load_config(None, ["network.hidden=[16, 16]"])
    keys, stop, run_dir = Keys(run_id), threading.Event(), tmp_path / "run"
    pending = tmp_path / "journal" / "evaluator.pending"
    screen = evaluation(3, -80.0, 10)
    dead = ResultSender(bus(), keys, 5.0, pending)
    dead.send(screen)
    dead.close()
    assert pending.exists()

    learner = Learner(cfg, bus(), keys, run_dir, stop)
    sender = ResultSender(bus(), keys, 5.0, pending)
    try:
        assert sender.send_pending()
        assert not delivered(learner, sender) and not pending.exists()
        assert logged_evals(run_dir) == [screen.identity]
        bus().put(keys.eval_results, b"\x93garbage")
        deadline = time.monotonic() + 30
        while learner.protocol_errors == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert learner.protocol_errors == 1
        sender.send(screen)
        assert delivered(learner, sender) and not pending.exists()
        sender.send(evaluation(3, -75.0, 100))
        assert not delivered(learner, sender)
        assert learner.stats()["eval_results"] == {"logged": 2, "resends_dropped": 1}
    finally:
        learner.close()
    assert logged_evals(run_dir) == [screen.identity, (3, 100, False)]

    restarted = Learner(cfg, bus(), keys, run_dir, stop)
    try:
        sender.send(screen)
        assert delivered(restarted, sender)
        sender.send(evaluation(restarted.core.version, -70.0, 100, final=True))
        assert not delivered(restarted, sender) and restarted.books.progress.final_eval["mean_return"] == -70.0
        assert [e["episodes"] for e in restarted.books.progress.evals] == [10, 100]
    finally:
        restarted.close()
    assert logged_evals(run_dir) == [screen.identity, (3, 100, False), (restarted.core.version, 100, True)]


def test_an_evaluation_is_asked_again_until_a_learner_answers(bus, run_id, tmp_path):
    """No learner yet: the result waits (on disk) and is resent; once one is up, a resend is acknowledged."""
    cfg = load_config(None, ["network.hidden=[16, 16]"])
    keys, stop = Keys(run_id), threading.Event()
    pending = tmp_path / "journal" / "evaluator.pending"
    sender = ResultSender(bus(), keys, 0.1, pending)
    sender.send(evaluation(1, -100.0, 10))
    time.sleep(0.3)
    assert not sender.delivered() and pending.exists()
    learner = Learner(cfg, bus(), keys, tmp_path / "run", stop)
    try:
        assert not delivered(learner, sender)
    finally:
        learner.close()
    assert sender.resent >= 2 and not pending.exists()
    assert logged_evals(tmp_path / "run") == [(1, 10, False)]
