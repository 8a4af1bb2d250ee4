"""The evaluation actor's part in the policy a run delivers (``eval.deliver = "best"``), driven on the
in-memory bus against the learner's real ``RunLog``: the final weights' own evaluation is one candidate
among the full ones, the final evaluation plays the best of them again on episodes no other evaluation
played, and a restarted evaluator takes up the candidate in flight and reuses no seeds."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from actors.evaluator import EvaluationActor, play_greedy
from actors.outcomes import outcome_rule
from actors.policy import NumpyQNetwork
from learner.durable import read_checkpoint
from learner.run_log import RunLog
from protocol.bus import WallClock
from protocol.codec import decode, encode
from protocol.config import load_config
from protocol.envs import make_env
from protocol.keys import Keys
from protocol.memory_bus import MemoryBus, MemoryNetwork, NetworkFaults, VirtualClock
from protocol.messages import EvalResult, PolicyWeights

SMALL = ["network.hidden=[16]", "eval.every_steps=100", "eval.episodes=3", "eval.screen_episodes=0",
         'run.env_id="CartPole-v1"', 'run.algo="ddqn"']
CFG = load_config(None, SMALL)


class Learner:
    """The learner's side of evaluations: weights published and served, results logged by ``RunLog`` and
    acknowledged as the learner acknowledges them."""

    def __init__(self, network: MemoryNetwork, keys: Keys, run_dir, cfg=CFG) -> None:
        self.bus, self.keys = MemoryBus(network, "learner"), keys
        self.alive = self.bus.announce(keys.alive("learner", 0))
        run_dir.mkdir()
        self.books = RunLog(cfg, run_dir, [0], WallClock())
        self.rng = np.random.default_rng(1)
        self.latest: PolicyWeights | None = None
        self.bus.serve(keys.weights_latest, lambda key, payload: encode(self.latest))
        self.bus.subscribe(keys.eval_results, self.on_result)
        self.replies: list[tuple[tuple[int, int, bool], bool]] = []

    def on_result(self, key: str, payload: bytes) -> None:
        result = decode(payload, EvalResult)
        logged, _ = self.books.evaluation(result)
        self.replies.append((result.identity, logged))
        self.bus.put(self.keys.eval_acks, encode(self.books.ack(result, logged)))

    def publish(self, version: int, final: bool = False, held: bool = True) -> PolicyWeights:
        """Publish weights ``version``; not ``held``: the books never hold them, as after a restart of the
        learner that published them."""
        params = [self.rng.normal(size=(4, 16)).astype(np.float32), np.zeros(16, np.float32),
                  self.rng.normal(size=(16, 2)).astype(np.float32), np.zeros(2, np.float32)]
        self.latest = PolicyWeights(version=version, env_steps=100 * version, updates=version, dropout=0.1,
                                    params=params, final=final)
        if held:
            self.books.remember(version, params)
        self.bus.put(self.keys.weights, encode(self.latest))
        return self.latest


def drive(network: MemoryNetwork, evaluator: EvaluationActor, until=lambda: False, steps: int = 60) -> None:
    for _ in range(steps):
        network.deliver_due()
        done = evaluator.step() is None
        network.deliver_due()
        if done or until():
            break


def replay(weights: PolicyWeights, seed: int) -> float:
    returns, _ = play_greedy(make_env(CFG.run.env_id), NumpyQNetwork.from_weights(weights), CFG.eval.episodes, seed,
                             outcome_rule(CFG.run.env_id))
    return float(returns.mean())


def evaluate_five_versions(tmp_path, network: MemoryNetwork, restart: bool) -> Learner:
    """Versions 1-4, then the final 5, each evaluated in full; with ``restart`` the evaluator dies once the
    final weights' own evaluation is acknowledged, before it took the acknowledgement in (so its result
    is still pending in the journal), and a successor finishes. The final evaluation must play the best
    of the five logged scores again, on the sixth block of seeds, and ``best.ckpt`` must be those weights."""
    keys, stop = Keys("deliver"), threading.Event()
    learner = Learner(network, keys, tmp_path / "run")
    published = {1: learner.publish(1)}
    evaluator = EvaluationActor(CFG, MemoryBus(network, "evaluator"), keys, stop, tmp_path / "journal")
    drive(network, evaluator, steps=6)
    for version in range(2, 5):
        published[version] = learner.publish(version)
        drive(network, evaluator, steps=6)
    published[5] = learner.publish(5, final=True)
    drive(network, evaluator, until=lambda: (5, 3, False) in evaluator.sender.acked)
    logged = {e["weight_version"]: e["mean_return"] for e in learner.books.progress.evals}
    assert sorted(logged) == [1, 2, 3, 4, 5]
    assert max(logged, key=logged.get) == 5, "the weights' seed makes the candidate in flight the best"
    if restart:
        evaluator.close()
        evaluator = EvaluationActor(CFG, MemoryBus(network, "successor"), keys, stop, tmp_path / "journal")
        assert evaluator.journal.begun == 5 and evaluator.journal.unconfirmed is not None
    drive(network, evaluator)
    assert evaluator.final_sent
    final = learner.books.progress.final_eval
    assert final["weight_version"] == 5 and final["env_steps"] == 500
    assert final["mean_return"] == pytest.approx(replay(published[5], CFG.actor_seed(-1) + 10_000 * 5), abs=1e-4)
    assert evaluator.journal.begun == 6 and evaluator.journal.played >= {(v, 3, False) for v in range(1, 6)}
    delivered = read_checkpoint(tmp_path / "run" / "checkpoints" / "best.ckpt")
    np.testing.assert_array_equal(delivered["params"][0], published[5].params[0])
    assert learner.books.stats(5)["best_eval"]["mean_return"] == logged[5]
    assert not (tmp_path / "run" / "checkpoints" / "candidates").exists()
    evaluator.close()
    return learner


@pytest.mark.parametrize("restart", [False, True], ids=["one_evaluator", "restarted_with_the_candidate_pending"])
def test_the_final_evaluation_plays_the_best_candidate_again_on_episodes_of_its_own(tmp_path, restart: bool) -> None:
    evaluate_five_versions(tmp_path, MemoryNetwork(VirtualClock(), 0), restart)


def test_a_candidate_whose_result_or_acknowledgement_came_twice_still_counts(tmp_path) -> None:
    learner = evaluate_five_versions(tmp_path, MemoryNetwork(VirtualClock(), 0, NetworkFaults(duplicate=0.9)),
                                     restart=False)
    assert sum(not logged for _, logged in learner.replies) >= 3, "results came twice, acknowledged as resends"


def test_a_candidate_whose_weights_the_learner_no_longer_held_is_not_chosen(tmp_path) -> None:
    """The best-scoring weights (v5, as above) were published by a learner that restarted before their
    result came: the learner logs the evaluation but keeps no weights, says so, and the evaluator
    delivers the best of the others, whose weights ``best.ckpt`` holds."""
    network, keys, stop = MemoryNetwork(VirtualClock(), 0), Keys("unheld"), threading.Event()
    learner = Learner(network, keys, tmp_path / "run")
    evaluator = EvaluationActor(CFG, MemoryBus(network, "evaluator"), keys, stop, tmp_path / "journal")
    published = {}
    for version in range(1, 6):
        published[version] = learner.publish(version, held=version != 5)
        drive(network, evaluator, steps=6)
    published[6] = learner.publish(6, final=True)
    drive(network, evaluator)
    logged = {e["weight_version"]: e["mean_return"] for e in learner.books.progress.evals}
    assert sorted(logged) == [1, 2, 3, 4, 5, 6] and max(logged, key=logged.get) == 5
    assert (5, 3, False) in evaluator.sender.acked and (5, 3, False) not in evaluator.sender.kept
    chosen = max((v for v in logged if v != 5), key=logged.get)
    assert learner.books.progress.final_eval["weight_version"] == chosen
    delivered = read_checkpoint(tmp_path / "run" / "checkpoints" / "best.ckpt")
    np.testing.assert_array_equal(delivered["params"][0], published[chosen].params[0])
    evaluator.close()


def test_a_successor_plays_the_full_evaluation_a_passing_screen_earned(tmp_path) -> None:
    """Screens of 2 episodes, every one passing: the evaluator dies once v1's screen is acknowledged,
    before it played the full evaluation the screen earned; its successor plays that one (not a new
    screen of v1), and waits for the next evaluation step as the first would have."""
    cfg = load_config(None, [*SMALL, "eval.screen_episodes=2", "run.solve_threshold=-1000.0",
                             "run.stop_when_solved=false"])
    network, keys, stop = MemoryNetwork(VirtualClock(), 0), Keys("due"), threading.Event()
    learner = Learner(network, keys, tmp_path / "run", cfg)
    learner.publish(1)
    evaluator = EvaluationActor(cfg, MemoryBus(network, "evaluator"), keys, stop, tmp_path / "journal")
    drive(network, evaluator, until=lambda: (1, 2, False) in evaluator.sender.acked)
    assert [identity for identity, _ in learner.replies] == [(1, 2, False)]
    evaluator.close()
    successor = EvaluationActor(cfg, MemoryBus(network, "successor"), keys, stop, tmp_path / "journal")
    assert successor.journal.full_due.version == 1 and successor.journal.next_at == 200
    drive(network, successor, steps=10)
    assert [identity for identity, logged in learner.replies if logged] == [(1, 2, False), (1, 3, False)]
    assert successor.journal.full_due is None
    successor.close()


def test_an_evaluator_killed_as_it_sends_a_passing_screen_has_journaled_the_full_evaluation_it_earned(tmp_path):
    """The screen is marked played and its full evaluation due in one write, before the result leaves."""
    cfg = load_config(None, [*SMALL, "eval.screen_episodes=2", "run.solve_threshold=-1000.0"])
    network, keys, stop = MemoryNetwork(VirtualClock(), 0), Keys("dying"), threading.Event()
    learner = Learner(network, keys, tmp_path / "run", cfg)
    learner.publish(1)
    evaluator = EvaluationActor(cfg, MemoryBus(network, "evaluator"), keys, stop, tmp_path / "journal")

    def killed(result: EvalResult) -> None:
        raise KeyboardInterrupt("killed while sending")

    evaluator.sender.send = killed
    with pytest.raises(KeyboardInterrupt):
        drive(network, evaluator)
    evaluator.close()
    successor = EvaluationActor(cfg, MemoryBus(network, "successor"), keys, stop, tmp_path / "journal")
    assert (1, 2, False) in successor.journal.played and successor.journal.full_due.version == 1
    drive(network, successor, steps=10)
    assert [identity for identity, logged in learner.replies if logged] == [(1, 3, False)]
    successor.close()


def test_with_deliver_final_the_final_weights_own_evaluation_is_the_final_one(tmp_path) -> None:
    cfg = load_config(None, [*SMALL, 'eval.deliver="final"'])
    network, keys, stop = MemoryNetwork(VirtualClock(), 0), Keys("final"), threading.Event()
    learner = Learner(network, keys, tmp_path / "run", cfg)
    learner.publish(1)
    evaluator = EvaluationActor(cfg, MemoryBus(network, "evaluator"), keys, stop, tmp_path / "journal")
    drive(network, evaluator, steps=6)
    learner.publish(2, final=True)
    drive(network, evaluator)
    assert [identity for identity, _ in learner.replies] == [(1, 3, False), (2, 3, True)]
    assert not (tmp_path / "run" / "checkpoints").exists() and not (tmp_path / "journal" / "evaluator.best").exists()
    evaluator.close()
