"""The operator's rules without a browser or a bus: queue, lease, hold, claims, keys; and the actor's Guidance
talking to the real Operator through a plain function call, on a manual clock."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from actors.core import ActorCore
from actors.guidance import WAIT_POLL_S, Guidance
from expert_service.backends import HeuristicExpert
from expert_service.keymaps import keymap_for
from expert_service.operator import Operator
from expert_service.panel import Panel
from learner.network import QNetwork
from protocol.config import load_config
from protocol.messages import SOURCES, EpisodeSummary, InterventionReply, InterventionRequest, PolicyWeights
from protocol.operator import OperatorState

OBS = np.array([0.1, 1.2, -0.3, -0.5, 0.05, 0.0, 0.0, 0.0], np.float32)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0
        self.on_sleep = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt
        for hook in self.on_sleep:
            hook(self.t)


def beat(op, clock, seconds, keys=()):
    """The page's heartbeat every 0.1 s for ``seconds``."""
    for _ in range(round(seconds / 0.1)):
        clock.t += 0.1
        op.page_input(keys)


def request(actor=0, b=1.0, lam=0.5, step=0, held=False, episode=0, agent_action=1):
    return InterventionRequest(actor_id=actor, episode=episode, step=step, obs=OBS, agent_action=agent_action,
                               b=b, lam=lam, held=held, n_actions=4)


def operator(clock, fallback=None, **kw):
    args = dict(offer_timeout_s=1.0, lease_s=0.15, min_hold_s=1.0, pace_hz=50.0) | kw
    return Operator(keymap_for("LunarLander-v3", 4), fallback, clock=clock, **args)


def test_keymap_follows_the_set_of_held_keys():
    lander = keymap_for("LunarLander-v3", 4)
    assert lander.action([]) == 0 and lander.action(["ArrowUp"]) == 2 and lander.action(["w"]) == 2
    assert lander.action(["ArrowUp", "ArrowLeft"]) == 1 and lander.action(["d", "ArrowUp"]) == 3
    assert lander.action(["ArrowUp", "ArrowLeft", "d"]) == 0  # a set not in the map is the no-op
    assert lander.action(["ArrowUp", "x"]) == 2               # unmapped keys do not count
    cart = keymap_for("CartPole-v1", 2)
    assert (cart.action(["a"]), cart.action(["ArrowRight"])) == (0, 1)
    acro = keymap_for("Acrobot-v1", 3)
    assert (acro.action([]), acro.action(["ArrowLeft"]), acro.action(["ArrowRight"])) == (1, 0, 2)
    other = keymap_for("Taxi-v3", 6)
    assert other.action(["5"]) == 5 and other.action(["7"]) == 0 and other.action(["5", "3"]) == 0


def test_requests_queue_most_uncertain_first_and_one_actor_is_flown():
    clock = Clock()
    op = operator(clock)
    op.page_input([])
    assert op.answer(request(actor=0, b=0.7, lam=0.5)).wait
    assert op.answer(request(actor=1, b=1.5, lam=0.5)).wait
    assert [q["actor"] for q in op.snapshot()["queue"]] == [1, 0]
    assert op.state() == (1, -1, True)                        # the head is the watched actor
    clock.t += 0.1
    op.page_input(["ArrowUp"])
    flown = op.answer(request(actor=1, b=1.5, lam=0.5))
    assert (flown.action, flown.intervene, flown.source, flown.hold, flown.pace_hz) == (2, True, "human", True, 50.0)
    assert flown.latency_s == pytest.approx(0.1)
    for _ in range(10):                                        # the other keeps asking and waiting ...
        assert op.answer(request(actor=0, b=0.7, lam=0.5)).wait
        clock.t += 0.1
        op.page_input(["ArrowUp"])
    late = op.answer(request(actor=0, b=0.7, lam=0.5))        # ... until its offer times out: the agent acts
    assert (late.intervene, late.wait, late.latency_s) == (False, False, pytest.approx(1.1))
    assert op.stats()["fallbacks"] == {"agent": 1} and op.stats()["human_answers"] == 1


def test_no_key_while_flying_is_the_persons_no_op_and_control_returns_after_the_minimum_hold():
    clock = Clock()
    op = operator(clock)
    op.page_input(["w"])
    assert op.answer(request(step=0)).intervene               # holding a mapped key takes the offer at once
    op.page_input([])
    for step in range(1, 10):
        clock.t += 0.1
        op.page_input([])
        answer = op.answer(request(step=step, b=0.1, lam=0.5, held=True))
        assert (answer.action, answer.intervene, answer.source) == (0, True, "human")
    clock.t += 0.11
    op.page_input([])
    back = op.answer(request(step=10, b=0.1, lam=0.5, held=True))
    assert (back.intervene, back.hold, back.action) == (False, False, 1)
    assert op.flying == -1 and op.ends["b < lambda"] == 1


def test_a_heartbeat_that_slips_past_the_lease_drops_the_keys_and_pauses_the_flight_without_ending_it():
    clock = Clock()
    op = operator(clock, fallback=HeuristicExpert("LunarLander-v3").answer)
    op.page_input(["ArrowUp"])
    assert op.answer(request()).source == "human"
    clock.t += 0.4                                             # > lease, no heartbeat: a timer slipped
    paused = op.answer(request(step=1, held=True))
    assert paused.wait and not paused.intervene and op.held == frozenset()   # no key acts, the actor waits
    assert op.answer(request(step=1, held=True)).wait
    clock.t += 0.01
    op.page_input(["ArrowUp"])                                 # the page again: the flight goes on
    answer = op.answer(request(step=1, held=True))
    assert (answer.source, answer.action, answer.hold) == ("human", 2, True)
    assert op.ends == {} and op.stats()["lease_lapses"] == 1 and op.stats()["lease_ends_live"] == 0


def test_a_frozen_page_loses_the_actor_and_if_it_comes_back_the_end_counts_as_one_while_live():
    clock = Clock()
    op = operator(clock, fallback=HeuristicExpert("LunarLander-v3").answer)
    op.page_input(["ArrowUp"])
    assert op.answer(request()).source == "human"
    clock.t += 1.1                                             # silent past PAGE_GONE_S: frozen (or gone)
    answer = op.answer(request(step=1, held=True))
    assert (answer.source, answer.intervene) == ("heuristic", True)
    assert op.ends == {"lease": 1} and op.state() == (0, -1, False) and op.stats()["lease_ends_live"] == 0
    op.page_input([])                                          # it was still there: a live page lost its flight
    assert op.stats()["lease_ends_live"] == 1 and op.state() == (0, -1, True)


def test_a_closed_page_ends_the_flight_at_once_and_not_as_one_while_live():
    clock = Clock()
    op = operator(clock, fallback=HeuristicExpert("LunarLander-v3").answer)
    op.page_input(["ArrowUp"])
    assert op.answer(request()).source == "human"
    op.page_gone()
    assert op.ends == {"lease": 1} and op.held == frozenset() and op.flying == -1
    assert op.answer(request(step=1, held=True)).source == "heuristic"
    op.page_input([])                                          # a new page
    assert op.stats()["lease_ends_live"] == 0


def test_a_hidden_page_gives_the_actor_back_and_takes_no_offer():
    clock = Clock()
    op = operator(clock, fallback=HeuristicExpert("LunarLander-v3").answer)
    op.page_input(["ArrowUp"])
    assert op.answer(request()).source == "human"
    op.page_input(["ArrowUp"], visible=False)
    assert op.ends == {"hidden": 1} and op.held == frozenset() and op.snapshot()["hidden"]
    assert op.answer(request(actor=1)).source == "heuristic"   # nobody is looking: nothing waits
    op.page_input([])
    assert op.answer(request(actor=2)).wait


def test_without_a_page_nothing_waits():
    op = operator(Clock(), fallback=HeuristicExpert("LunarLander-v3").answer)
    answer = op.answer(request())
    assert (answer.wait, answer.source) == (False, "heuristic") and op.stats()["fallbacks"] == {"heuristic": 1}


def test_space_claims_the_watched_actor_and_releases_it():
    clock = Clock()
    op = operator(clock)
    op.page_watch(3)
    op.page_input([" "])
    assert op.state() == (3, 3, True)
    held = op.answer(request(actor=3, b=0.0, lam=0.5, held=True))
    assert (held.source, held.hold) == ("human", True)        # a claim ignores b < λ
    beat(op, clock, 5.0)
    assert op.answer(request(actor=3, step=1, b=0.0, lam=0.5, held=True)).intervene
    op.page_input([" "])
    assert op.state() == (3, -1, True) and op.ends["released"] == 1
    assert not op.answer(request(actor=3, step=2, b=0.9, lam=0.5)).wait   # not offered again right away


def answer_as_reply(answer) -> InterventionReply:
    return InterventionReply(action=answer.action, intervene=answer.intervene, expert_id="0", source=answer.source,
                             hold=answer.hold, pace_hz=answer.pace_hz, wait=answer.wait)


def guided(clock, op, actor_id=0):
    return Guidance(lambda request: answer_as_reply(op.answer(request)), clock, clock.sleep, actor_id=actor_id)


def decide(guidance, b, wants_expert, step, lam=0.5):
    """(action, source, held) of one step as ActorCore takes it: the expert's reply, or the agent's 1."""
    held = guidance.holding
    reply = guidance.decide(request(actor=guidance.actor_id, b=b, lam=lam, step=step), wants_expert)
    return (reply.action, reply.source, held) if reply is not None else (1, "agent", held)


def test_guidance_waits_while_queued_then_follows_the_person_at_the_pace():
    clock = Clock()
    op = operator(clock)
    guidance = guided(clock, op)
    op.page_input([])
    clock.on_sleep.append(lambda t: op.page_input(["ArrowUp"] if t >= 100.1 else []))
    assert decide(guidance, 1.0, True, 0) == (2, "human", False)
    assert guidance.waits == pytest.approx(0.1 / WAIT_POLL_S, abs=1)
    times = []
    for step in range(1, 6):
        decision = decide(guidance, 0.1, False, step)   # b < λ: asked only because held
        times.append(clock.t)
        assert decision == (2, "human", True)
    assert np.diff(times) == pytest.approx(1 / 50)
    clock.on_sleep.clear()
    clock.t += 1.0
    op.page_input([])
    assert decide(guidance, 0.1, False, 6) == (1, "agent", True)   # min hold over: back
    assert decide(guidance, 0.1, False, 7) == (1, "agent", False)  # and no more asking


def test_guidance_gives_up_a_wait_when_the_offer_times_out_and_asks_on_a_claim():
    clock = Clock()
    op = operator(clock, offer_timeout_s=0.5)
    guidance = guided(clock, op, actor_id=2)
    clock.on_sleep.append(lambda t: op.page_input([]))
    op.page_input([])
    assert decide(guidance, 1.0, True, 0) == (1, "agent", False)
    assert guidance.waits == pytest.approx(0.5 / WAIT_POLL_S, abs=1)
    op.page_watch(2)
    op.page_input([" "])
    guidance.on_operator_state(OperatorState(operator_id="0", watch=2, claim=2, present=True))
    assert decide(guidance, 0.0, False, 1) == (0, "human", True)
    guidance.on_operator_state(OperatorState(operator_id="0", watch=2, claim=1, present=True))
    assert guidance.claimed is False


def test_actor_core_asks_a_person_through_guidance_and_their_no_ops_are_theirs():
    """ActorCore's expert step with the real Operator as ``ask``: λ is sent for real, a held key is the
    person's action and no key their no-op (never ε-explored), held steps are paced, b < λ ends it."""
    clock = Clock()
    op = operator(clock)
    cfg = load_config(overrides=["network.hidden=[16]", "control.mode=fixed", "control.threshold=0.5",
                                 "uncertainty.tau_inv=0.5", "exploration.eps_start=1", "exploration.eps_end=1"])
    requests = []

    def ask(req):
        requests.append(req)
        return answer_as_reply(op.answer(req))

    core = ActorCore(cfg, 0, 8, 4, ask, clock=clock, sleep=clock.sleep)
    params = [np.zeros_like(p) for p in QNetwork(8, 4, [16], 0.1).export()]   # b is exactly tau^-1 = 0.5
    core.set_weights(PolicyWeights(version=1, env_steps=0, updates=0, dropout=0.1, params=params, final=False))
    op.page_input(["ArrowUp"])
    decisions, times = [core.select(OBS)], [clock.t]
    for _ in range(5):
        op.page_input([])
        decisions.append(core.select(OBS))
        times.append(clock.t)
    assert [(d.action, d.source) for d in decisions] == [(2, "human")] + [(0, "human")] * 5
    assert [(r.lam, r.held) for r in requests] == [(0.5, False)] + [(0.5, True)] * 5
    assert np.diff(times) == pytest.approx(1 / 50)
    rows, _ = core.observe(OBS, decisions[1], 0.0, OBS, True, False)
    assert {row.source for row in rows} == {SOURCES.index("human")} and {row.action for row in rows} == {0}
    core.control.threshold = 1.0                                # b < λ from now on
    clock.t += 1.0
    op.page_input([])
    back = core.select(OBS)
    assert back.source == "agent" and (requests[-1].held, requests[-1].lam) == (True, 1.0)
    assert core.select(OBS).source == "agent" and len(requests) == 7   # no longer asked


def test_the_panel_counts_a_resent_episode_summary_once():
    panel = Panel()
    first = EpisodeSummary(actor_id=0, seq=0, episode=0, ret=120.0, length=200, expert_steps=50, handovers=6, watched=50,
                           gaps=np.full(5, 10, np.int32),
                           person_gaps=np.zeros(0, np.int32), outcome="success", env_steps=200, policy_version=1)
    for summary in (first, first, dataclasses.replace(first, actor_id=1), dataclasses.replace(first, seq=1, episode=2)):
        panel.on_episode(summary)
    assert panel.snapshot()["episodes"] == 3 and panel.snapshot()["wins"] == 3
    assert panel.snapshot()["expert_share"] == 0.25


def test_the_page_watches_the_first_actor_then_the_last_that_asked_so_space_has_one_to_take():
    clock = Clock()
    op = operator(clock)
    op.page_input([])
    assert op.state()[0] == -1
    op.actor_seen(2)
    op.actor_seen(0)
    assert op.state()[0] == 0                                   # the first actor, before anyone asked
    assert op.answer(request(actor=2)).wait
    clock.t += 0.6                                              # its offer went stale: actor 2 moved on
    op.page_input([])
    assert op.snapshot()["queue"] == [] and op.state()[0] == 2  # the last that asked
    op.page_watch(0)
    assert op.state()[0] == 0                                   # the person's choice, until another asks
    clock.t += 0.05
    op.page_input([" "])
    assert op.state() == (0, 0, True) and op.snapshot()["actors"] == [0, 2]
