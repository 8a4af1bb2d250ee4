"""The learner's roster, the end of its run and its figures, without a bus; and the end of the run on one."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from learner.core import LearnerCore
from learner.durable import DurableStore
from learner.files import RunFiles
from learner.roster import Ending, Insist, Roster, run_stats
from learner.run_log import RunLog
from learner.service import Learner
from protocol.bus import WallClock
from protocol.codec import decode, encode
from protocol.config import load_config
from protocol.keys import Keys
from protocol.memory_bus import MemoryBus, MemoryNetwork, Simulation, VirtualClock
from protocol.messages import ActorStatus, PolicyWeights
from protocol.resend import Resender


def status(actor_id: int, steps: int, done: bool) -> ActorStatus:
    return ActorStatus(actor_id=actor_id, env_steps=steps, episodes=3, chunks_sent=2, transitions_sent=steps,
                       resent_chunks=1, expert_steps=5, handovers=2, watched=9, expert_timeouts=0, weight_versions=4,
                       aborted=1, done=done)


def test_an_actor_is_done_when_it_says_so_or_after_the_grace_it_has_been_gone():
    roster = Roster([0, 1], grace_s=15.0)
    roster.on_status(status(0, 100, done=True))
    roster.on_status(status(7, 100, done=True))
    assert roster.done(0, 0.0) and not roster.done(1, 0.0) and 7 not in roster.status
    roster.on_presence(1, alive=False, now=10.0)
    assert not roster.done(1, 24.9) and roster.done(1, 25.0) and roster.finished(25.0)
    roster.on_presence(1, alive=True, now=20.0)
    assert not roster.done(1, 100.0) and roster.running(100.0) == [1]
    roster.on_status(status(1, 50, done=True))
    assert roster.finished(100.0) and roster.running(100.0) == [0, 1]


def test_a_late_copy_of_an_older_status_does_not_undo_a_newer_one():
    """Statuses may overtake each other on a network that delays; the roster keeps the furthest along,
    and a resent final status is taken again (the learner acknowledges each)."""
    roster = Roster([0], grace_s=15.0)
    assert roster.on_status(status(0, 100, done=False)) and roster.on_status(status(0, 120, done=True))
    assert not roster.on_status(status(0, 100, done=False)) and not roster.on_status(status(0, 120, done=False))
    assert roster.done(0, 0.0) and roster.figures({0: 120})["sent"] == 120 and roster.final_logged() == {0}
    assert roster.on_status(status(0, 120, done=True))
    assert roster.on_status(status(0, 130, done=False)) and not roster.done(0, 0.0)


def test_the_evaluator_s_token_is_kept_apart_from_the_actors():
    roster = Roster([0], grace_s=15.0)
    roster.on_presence(None, alive=True, now=0.0)
    assert roster.evaluator_alive and roster.departed == {} and not roster.finished(100.0)
    roster.on_presence(None, alive=False, now=1.0)
    assert not roster.evaluator_alive and roster.running(100.0) == [0]


def test_a_recovered_learner_counts_every_actor_as_gone_until_it_is_seen():
    roster = Roster([0, 1], grace_s=15.0)
    roster.all_departed(5.0)
    roster.on_presence(0, alive=True, now=6.0)
    assert roster.running(19.9) == [0, 1] and roster.running(20.0) == [0]


def ending(alive: bool) -> tuple[Ending, list[bytes], VirtualClock]:
    cfg = load_config(None, ["transport.final_eval_timeout_s=100", "transport.departure_grace_s=15"])
    clock, sent = VirtualClock(), []
    final = Resender(sent.append, 2.5, clock)
    final.put(0, b"final weights")
    return Ending(cfg.transport, clock.now(), alive, final), sent, clock


def test_the_final_weights_are_resent_until_the_final_evaluation_is_logged():
    end, sent, clock = ending(alive=True)
    for t in (1.0, 2.5, 5.0):
        clock.advance_to(t)
        assert end.over(clock.now(), final_logged=False) is None
    assert sent == [b"final weights"] * 3 and end.pause(clock.now()) <= 2.5
    assert end.over(6.0, final_logged=True) == "final evaluation logged" and not end.final.pending


def test_the_wait_ends_when_the_evaluator_is_gone_for_the_grace_or_at_the_deadline():
    end, _, _ = ending(alive=True)
    end.on_evaluator(False, 10.0)
    assert end.over(25.0, final_logged=False) is None
    assert end.over(25.1, final_logged=False) == "no evaluator"
    end, _, _ = ending(alive=True)
    assert end.over(99.9, final_logged=False) is None
    assert end.over(100.0, final_logged=False).startswith("no final evaluation")


def farewell() -> tuple[Insist, list[bytes], VirtualClock]:
    cfg = load_config(None, ["transport.resend_after_s=2.5", "transport.departure_grace_s=15"])
    clock, sent = VirtualClock(), []
    shutdown = Resender(sent.append, cfg.transport.resend_after_s, clock)
    shutdown.put(0, b"shutdown")
    return Insist(cfg.transport, clock.now(), shutdown, "role(s)"), sent, clock


def test_shutdown_is_resent_while_another_role_is_there_and_no_more_once_none_is():
    bye, sent, clock = farewell()
    for t in (1.0, 2.5, 4.0, 5.0):
        clock.advance_to(t)
        assert bye.over(clock.now(), left=2) is None
        assert 0 < bye.pause(clock.now()) <= Insist.LOOK_S
    assert sent == [b"shutdown"] * 3
    assert bye.over(5.2, left=0) == "no role(s) left" and sent == [b"shutdown"] * 3
    clock.advance_to(9.0)
    assert bye.over(clock.now(), left=2) == "no role(s) left" and sent == [b"shutdown"] * 3 and bye.sent == 3


def test_the_resends_of_shutdown_end_after_the_departure_grace_with_roles_left():
    bye, sent, clock = farewell()
    clock.advance_to(14.9)
    assert bye.over(clock.now(), left=1) is None
    clock.advance_to(15.0)
    assert bye.over(clock.now(), left=1) == "1 role(s) still there after transport.departure_grace_s"
    assert len(sent) == 2 and bye.pause(clock.now()) == 0.0


def test_duplicated_is_counted_at_the_end_and_not_measured_before(tmp_path):
    cfg = load_config(None, ["network.hidden=[8]"])
    core = LearnerCore(cfg, 8, 4)
    roster = Roster(core.ledgers, 15.0)
    roster.on_status(status(0, 40, done=False))
    durable = DurableStore(tmp_path / "checkpoints")
    books = RunLog(cfg, tmp_path, core.ledgers, WallClock())
    extra = {"guidance": None, "redone_updates": 0, "recovery_problems": [], "protocol_errors": 0,
             "inbox_dropped_chunks": 0}
    try:
        early = run_stats(core, roster, books.stats(core.version), durable, extra, final=False)
        final = run_stats(core, roster, books.stats(core.version), durable, extra, final=True)
    finally:
        books.close()
        durable.close()
    assert early["transitions"]["duplicated"] is None and final["transitions"]["duplicated"] == 0
    assert early["transitions"]["lost"] == 40 and early["transitions"]["sent"] == 40
    assert early["aborted"] == 1 and early["handovers"] == 2 and early["actors"]["0"]["weight_versions"] == 4


def test_the_learner_resends_its_final_weights_every_transport_resend_after_s(tmp_path):
    """The one resend period of the transport serves the final weights too: with no evaluator to
    acknowledge them, they go out again every ``transport.resend_after_s`` until the grace is over."""
    cfg = load_config(None, ["network.hidden=[8]", "transport.resend_after_s=1.0", "transport.departure_grace_s=6"])
    keys, net = Keys("final"), MemoryNetwork(VirtualClock())
    sim, sent = Simulation(net), []
    watcher = MemoryBus(net, "watcher")
    watcher.subscribe(keys.weights, lambda _key, payload: sent.append(net.clock.now())
                      if decode(payload, PolicyWeights).final else None)
    learner = sim.add("learner", lambda bus: Learner(cfg, bus, keys, tmp_path / "run", threading.Event()))
    watcher.put(keys.actor_status(0), encode(status(0, 10, done=True)))
    try:
        assert sim.run(lambda: learner.done, max_virtual_s=60.0)
    finally:
        sim.close()
    assert len(sent) >= 5 and np.diff(sent) == pytest.approx([1.0] * (len(sent) - 1))


def test_the_actors_statuses_survive_a_restart_of_the_learner_across_checkpoints(tmp_path):
    """Each actor's latest status is in the log, carried into every segment a checkpoint starts, so a
    learner restarted after the actors ended (they will not speak again) still has their counts."""
    cfg = load_config(None, ["network.hidden=[8]", "learner.buffer_size=256", "run.actors=2"])
    core = LearnerCore(cfg, 8, 4)
    files = RunFiles(cfg, tmp_path, core, WallClock(), on_death=pytest.fail)
    taken = Roster(core.ledgers, 15.0, files.recovered_statuses)

    def arrives(msg: ActorStatus) -> None:
        if taken.on_status(msg):
            files.status(msg)

    try:
        arrives(status(0, 40, done=True))
        files.checkpoint(core, taken.status.values())
        arrives(status(1, 30, done=False))
        for _ in range(3):
            files.checkpoint(core, taken.status.values())
        arrives(status(1, 50, done=True))
    finally:
        files.close()
    again = RunFiles(cfg, tmp_path, LearnerCore(cfg, 8, 4), WallClock(), on_death=pytest.fail)
    again.close()
    assert sorted(p.name for p in (tmp_path / "checkpoints").glob("chunks-*"))[0] != "chunks-000000.log"
    roster = Roster(core.ledgers, 15.0, again.recovered_statuses)
    assert {i: (s.env_steps, s.done) for i, s in roster.status.items()} == {0: (40, True), 1: (50, True)}
    assert roster.finished(0.0) and roster.figures({0: 40, 1: 50})["sent"] == 90
