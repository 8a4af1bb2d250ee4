"""The in-memory bus and its simulation: delivery, liveliness and faults as the roles rely on them, and a
whole job that repeats bit for bit."""

from __future__ import annotations

import hashlib

import pytest

from deploy.cli import main
from deploy.simulate import MemoryRun, check_simulable
from expert_service.backends import HeuristicExpert
from protocol.bus import Refused, key_matches
from protocol.config import ConfigError, load_config
from protocol.guard import DEATHS
from protocol.memory_bus import MemoryBus, MemoryNetwork, NetworkFaults, Simulation, VirtualClock


def network(faults: NetworkFaults | None = None, seed: int = 0) -> tuple[MemoryNetwork, MemoryBus, MemoryBus]:
    net = MemoryNetwork(VirtualClock(), seed, faults)
    return net, MemoryBus(net, "a"), MemoryBus(net, "b")


def test_key_expressions_match_as_zenoh_s_do():
    assert key_matches("udwer/r/actor/*/transitions", "udwer/r/actor/3/transitions")
    assert not key_matches("udwer/r/actor/*/transitions", "udwer/r/actor/3/episodes")
    assert key_matches("udwer/r/metrics/**", "udwer/r/metrics/actor/0")
    assert key_matches("udwer/r/metrics/**", "udwer/r/metrics")
    assert not key_matches("udwer/r/weights", "udwer/r/weights/latest")


def test_puts_arrive_in_order_once_delivered_and_wake_the_receiver():
    net, a, b = network()
    got = []
    b.subscribe("k/*", lambda key, payload: got.append((key, payload)))
    a.put("k/1", b"x")
    a.put("k/2", b"y")
    a.put("other", b"z")
    assert got == [] and not b.woken
    net.deliver_due()
    assert got == [("k/1", b"x"), ("k/2", b"y")] and b.woken


def test_a_query_is_answered_by_every_reachable_queryable_and_a_refusal_at_once():
    net, a, b = network()

    def answer(key: str, payload: bytes) -> bytes:
        if payload == b"bad":
            raise Refused("protocol error")
        return payload.upper()

    b.serve("q", answer)
    assert a.query("q", b"hi", timeout=2.0) == [b"HI"] and net.clock.now() == 0.0
    assert a.query("q", b"bad", timeout=2.0) == [] and net.clock.now() == 0.0
    net.set_router(up=False)
    assert a.query("q", b"hi", timeout=2.0) == [] and net.clock.now() == 2.0


def test_a_handler_that_raises_is_counted_and_recorded_as_its_role_s_death():
    """The rule of protocol/guard.py on the in-memory bus: nothing propagates into whoever delivered or
    asked; the death is counted and recorded with the endpoint's name, the asker gets no answer at once."""
    net, a, b = network()
    before = DEATHS["q"] + DEATHS["k"]
    b.serve("q", lambda key, payload: 1 / 0)
    b.subscribe("k", lambda key, payload: [].pop())
    assert a.query("q", b"hi", timeout=2.0) == [] and net.clock.now() == 0.0
    a.put("k", b"x")
    net.deliver_due()
    assert [(name, reason) for name, _, reason in net.deaths] == [
        ("b", "queryable q died: ZeroDivisionError: division by zero"),
        ("b", "subscriber k died: IndexError: pop from empty list")]
    assert DEATHS["q"] + DEATHS["k"] == before + 2


def test_an_expert_whose_backend_raises_fails_the_simulated_run_naming_it(tmp_path, monkeypatch):
    """On Zenoh the expert's process would exit 70 and be counted among thread_deaths; here the job is one
    process, so the run fails, saying which role died and why, and counts the death the same way."""
    def broken(self, request):
        raise RuntimeError("backend broke")

    monkeypatch.setattr(HeuristicExpert, "act", broken)
    summary = MemoryRun(load_config(None, SHORT), "broken-expert", tmp_path / "run").run()
    assert summary["status"] == "failed" and summary["thread_deaths"] == 1
    assert summary["failure"].startswith("expert-0 failed at ")
    assert summary["failure"].endswith("queryable udwer/broken-expert/expert/act died: RuntimeError: backend broke")


def test_liveliness_is_seen_by_watchers_and_vanishes_in_an_outage_and_with_its_endpoint():
    net, a, b = network()
    events = []
    b.watch("alive/*", lambda key, alive: events.append((key, alive)))
    token = a.announce("alive/x")
    net.deliver_due()
    assert b.alive("alive/*") == 1 and events == [("alive/x", True)]
    net.set_router(up=False)
    net.deliver_due()
    assert b.alive("alive/*") == 0 and events[-1] == ("alive/x", False)
    net.set_router(up=True)
    net.deliver_due()
    assert events[-1] == ("alive/x", True)
    token.close()
    net.deliver_due()
    assert events[-1] == ("alive/x", False)
    a.announce("alive/y")
    a.close()
    net.deliver_due()
    assert b.alive("alive/*") == 0 and events[-2:] == [("alive/y", True), ("alive/y", False)]


def test_a_cut_off_endpoint_neither_sends_nor_receives():
    net, a, b = network()
    got = []
    b.subscribe("k", lambda key, payload: got.append(payload))
    net.set_cut_off("a", cut=True)
    a.put("k", b"lost")
    net.set_cut_off("a", cut=False)
    a.put("k", b"kept")
    net.deliver_due()
    assert got == [b"kept"]


def delivered(seed: int) -> list[tuple[float, bytes]]:
    net, a, b = network(NetworkFaults(delay_s=0.5, drop=0.2, duplicate=0.2), seed)
    got = []
    b.subscribe("k", lambda key, payload: got.append((net.clock.now(), payload)))
    for i in range(200):
        a.put("k", str(i).encode())
    while net.events:
        net.clock.advance_to(net.next_event)
        net.deliver_due()
    return got


def test_a_faulty_network_delays_drops_duplicates_and_reorders_the_same_way_for_one_seed():
    got = delivered(seed=7)
    payloads = [p for _, p in got]
    assert len(set(payloads)) < 200 < len(payloads) + len(set(payloads))
    assert len(payloads) > len(set(payloads))
    assert payloads != sorted(payloads, key=int)
    assert all(t1 <= t2 for (t1, _), (t2, _) in zip(got, got[1:]))
    assert delivered(seed=7) == got and delivered(seed=8) != got


def test_a_person_as_the_expert_is_refused_on_the_memory_bus():
    with pytest.raises(ConfigError, match="human"):
        check_simulable(load_config(None, ['expert.backend="human"']))


def test_resuming_on_the_memory_bus_is_refused_with_what_to_do_instead(tmp_path, capsys):
    assert main(["run", "--resume", str(tmp_path), "--bus", "memory"]) == 2
    assert "run its command again" in capsys.readouterr().err


SHORT = ["network.hidden=[32, 32]", "run.steps=800", "learner.learning_starts=200", "learner.batch_size=32",
         "learner.updates_per_insert=1", "run.stop_when_solved=false", "eval.every_steps=400", "eval.episodes=3",
         "eval.screen_episodes=0"]
"""800 env steps, 600 updates, two evaluations and the final one: each part of a job, in a fraction of a second."""


def digests(run_dir) -> dict[str, str]:
    files = ("evals.jsonl", "episodes.jsonl", "checkpoints/final.ckpt")
    return {name: hashlib.sha256((run_dir / name).read_bytes()).hexdigest() for name in files}


def test_one_config_and_seed_give_the_same_run_bit_for_bit(tmp_path):
    """Two runs of seed 0 (the processes' code on the in-memory bus): the same evaluations, episodes and
    final weights, byte for byte; seed 1 differs."""
    runs = {}
    for name, seed in (("first", 0), ("second", 0), ("other", 1)):
        cfg = load_config(None, [*SHORT, f"run.seed={seed}"])
        summary = MemoryRun(cfg, name, tmp_path / name).run()
        assert summary["status"] == "ok" and summary["transitions"]["stored"] == 800
        runs[name] = digests(tmp_path / name)
    assert runs["first"] == runs["second"]
    assert all(runs["other"][k] != runs["first"][k] for k in runs["first"])


class Busy:
    """A role that is always ready, and whose every step costs a query's whole timeout (nobody answers)."""

    def __init__(self, bus: MemoryBus) -> None:
        self.bus, self.steps = bus, 0

    def step(self) -> float:
        self.steps += 1
        assert self.steps < 1000, "the simulation never looked at its bound"
        self.bus.query("nobody", b"", timeout=1.0)
        return 0.0

    def close(self) -> None:
        pass


def test_the_simulation_s_bound_holds_for_roles_that_are_never_idle():
    net = MemoryNetwork(VirtualClock())
    sim = Simulation(net)
    busy = sim.add("busy", Busy)
    assert not sim.run(lambda: False, max_virtual_s=10.0)
    assert net.clock.now() == 11.0 and busy.role.steps == 11


class Once:
    """A role that announces itself and is done at its first step."""

    def __init__(self, bus: MemoryBus) -> None:
        bus.announce("alive/once")

    def step(self) -> None:
        return None

    def close(self) -> None:
        pass


def test_a_role_that_is_done_is_gone_as_its_process_would_be():
    """Its liveliness token goes with it (a learner waiting on ended actors saw them alive for ever)."""
    net = MemoryNetwork(VirtualClock())
    sim, watcher = Simulation(net), MemoryBus(net, "watcher")
    sim.add("once", Once)
    assert watcher.alive("alive/*") == 1
    assert sim.run(lambda: sim.slot("once").done, max_virtual_s=10.0)
    assert watcher.alive("alive/*") == 0


class Sleeper:
    """A role that steps once and then sleeps for an hour."""

    def __init__(self, bus: MemoryBus) -> None:
        self.steps = 0

    def step(self) -> float:
        self.steps += 1
        return 3600.0

    def close(self) -> None:
        pass


def test_a_call_scheduled_at_a_virtual_time_runs_then_once_and_moves_the_clock_there():
    """``Simulation.call_at``: with every role asleep the clock goes to the call's time, not past it."""
    net = MemoryNetwork(VirtualClock())
    sim = Simulation(net)
    sleeper = sim.add("sleeper", Sleeper)
    calls: list[float] = []
    sim.call_at(2.5, lambda: calls.append(net.clock.now()))
    sim.call_at(7.0, lambda: calls.append(net.clock.now()))
    assert sim.run(lambda: len(calls) == 2, max_virtual_s=100.0)
    assert calls == [2.5, 7.0]
    assert net.clock.now() == 7.0 and sleeper.role.steps == 1

