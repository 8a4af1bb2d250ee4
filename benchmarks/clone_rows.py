"""What a finished run's own expert rows are worth cloned, against the run's greedy Q-network, and the two mixed by b.

    .venv/bin/python benchmarks/clone_rows.py RUN_DIR [RUN_DIR ...] [--episodes 100] [--quantiles 0.5,0.8,0.9]
        [--priors 0.001,0.01] [--weights final|best|solved]

For each run directory (of ``udwer run`` or a study, a method with an expert): the learner's weights
(``--weights``: ``checkpoints/final.ckpt`` by default, ``best`` for the delivered policy) and its guidance
dataset (``guidance.msgpack``: every row the expert chose). The rows are put in a replay as the ``bc``
baseline's learner holds them and cloned by the baselines' own imitation update
(``learner.imitation.ImitationPolicy``, ``bc.updates`` steps of ``learner.batch_size``, the run's network and
seed): no env step and no expert step beyond those the run paid for. Then, on the evaluator's episodes (the
reset seeds of ``Config.actor_seed(-1)``, greedy as the evaluator plays), it plays

- ``q``: the run's greedy agent, argmax of Q with dropout off;
- ``clone``: argmax of the clone's logits;
- ``gate<p>``: the run's own uncertainty gate with the clone standing in for the expert: b (eq. 1, the
  run's M passes and scalar) of the greedy action, and the clone acts where b ≥ λ, λ the p-quantile of b
  over the states of five greedy episodes on other seeds (10,000 on);
- ``prior<τ>`` (with ``--priors``): the clone as a prior beside the Q-network, discrete BCQ's filter
  (Fujimoto et al. 2019): argmax of Q over the actions whose clone probability is at least τ times the
  clone's most likely action's.

Prints one line per run and, over the runs, the IQM and the median of each; asserts nothing. The
question it answers: would the deliverable gain from falling back on the expert's cloned choices where
the agent is uncertain?
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from actors.core import agent_proposals  # noqa: E402
from actors.evaluator import play_episode  # noqa: E402
from actors.outcomes import OutcomeRule, outcome_rule  # noqa: E402
from actors.policy import NumpyQNetwork  # noqa: E402
from deploy.play import load_policy  # noqa: E402
from deploy.stats import iqm  # noqa: E402
from learner.guidance_data import read_guidance  # noqa: E402
from learner.imitation import ImitationPolicy  # noqa: E402
from learner.replay import ReplayBuffer  # noqa: E402
from protocol.config import Config, load_config  # noqa: E402
from protocol.envs import make_env  # noqa: E402

log = logging.getLogger("clone_rows")
CALIBRATION_SEED = 10_000
CALIBRATION_EPISODES = 5


def clone(cfg: Config, run_dir: Path, obs_dim: int, n_actions: int) -> tuple[NumpyQNetwork, int]:
    """The ``bc`` baseline's imitation of the run's guidance rows, and how many rows there were."""
    chunks = read_guidance([run_dir / "guidance.msgpack"])
    replay = ReplayBuffer.for_run(cfg, obs_dim)
    for chunk in chunks:
        replay.add(chunk, preloaded=True)
    policy = ImitationPolicy.from_config(cfg, obs_dim, n_actions)
    rng = np.random.default_rng(cfg.run.seed)
    for _ in range(cfg.bc.updates):
        policy.update(replay.sample(cfg.learner.batch_size, rng))
    return NumpyQNetwork(policy.online.export(), cfg.network.dropout, cfg.network.layer_norm), replay.size


def play(env: gym.Env, outcome: OutcomeRule, act: Callable[[np.ndarray], int], seed: int,
         episodes: int) -> tuple[float, int]:
    """Mean return and landings of ``episodes`` episodes of ``act``, episode i from the reset seed ``seed + i``."""
    played = [play_episode(env, act, seed + i, outcome) for i in range(episodes)]
    return float(np.mean([e.ret for e in played])), sum(e.outcome == "success" for e in played)


def one_run(run_dir: Path, episodes: int, quantiles: list[float], priors: list[float], weights: str) -> dict:
    cfg = load_config(str(run_dir / "config.json"), ["run.algo=bc"])
    env = make_env(cfg.run.env_id)
    obs_dim, n_actions = env.observation_space.shape[0], int(env.action_space.n)
    q = load_policy(run_dir, cfg, weights, obs_dim, n_actions)
    cloned, rows = clone(cfg, run_dir, obs_dim, n_actions)
    rng = np.random.default_rng(cfg.run.seed)
    U = cfg.uncertainty

    def greedy_and_b(obs: np.ndarray) -> tuple[int, float]:
        actions, b = agent_proposals(*q.mc_q_values_batch(np.asarray(obs, np.float32)[None], U.passes, rng), U)
        return int(actions[0]), float(b[0])

    seen: list[float] = []

    def calibrating(obs: np.ndarray) -> int:
        action, b = greedy_and_b(obs)
        seen.append(b)
        return action

    outcome = outcome_rule(cfg.run.env_id)
    play(env, outcome, calibrating, CALIBRATION_SEED, CALIBRATION_EPISODES)

    def gated(lam: float) -> Callable[[np.ndarray], int]:
        def act(obs: np.ndarray) -> int:
            action, b = greedy_and_b(obs)
            return int(np.argmax(cloned.q_values(obs))) if b >= lam else action
        return act

    def filtered(tau: float) -> Callable[[np.ndarray], int]:
        def act(obs: np.ndarray) -> int:
            logits = cloned.q_values(obs)
            allowed = np.exp(logits - logits.max()) >= tau
            return int(np.argmax(np.where(allowed, q.q_values(obs), -np.inf)))
        return act

    seed = cfg.actor_seed(-1)
    played = {"q": play(env, outcome, lambda o: int(np.argmax(q.q_values(o))), seed, episodes),
              "clone": play(env, outcome, lambda o: int(np.argmax(cloned.q_values(o))), seed, episodes)}
    for p in quantiles:
        played[f"gate{round(p * 100)}"] = play(env, outcome, gated(float(np.quantile(seen, p))), seed, episodes)
    for tau in priors:
        played[f"prior{tau:g}"] = play(env, outcome, filtered(tau), seed, episodes)
    return {"run": str(run_dir), "rows": rows, **{k: {"mean": m, "landed": n} for k, (m, n) in played.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--quantiles", default="0.5,0.8,0.9", help="the λ quantiles of b, comma-separated")
    parser.add_argument("--priors", default="", help="the τ of the clone-as-prior filter, comma-separated (none: off)")
    parser.add_argument("--weights", default="final", help="the run's weights the Q-network plays: final, best or solved")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    quantiles = [float(p) for p in args.quantiles.split(",")]
    priors = [float(t) for t in args.priors.split(",") if t]
    results = []
    for run_dir in args.runs:
        results.append(one_run(run_dir, args.episodes, quantiles, priors, args.weights))
        log.info("%s", json.dumps(results[-1]))
    for key in [k for k in results[0] if k not in ("run", "rows")]:
        means = [r[key]["mean"] for r in results]
        landed = [r[key]["landed"] for r in results]
        print(f"{key:8s} IQM {iqm(means):7.1f}  median {statistics.median(means):7.1f}  landed median "
              f"{statistics.median(landed):5.1f}  per run {', '.join(f'{m:.0f}' for m in means)}")
    beats = sum(r["clone"]["mean"] > r["q"]["mean"] for r in results)
    print(f"the clone above q on {beats} of {len(results)} runs")


if __name__ == "__main__":
    main()
