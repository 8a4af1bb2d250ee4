"""Per-operation costs of the hot paths, printed as a table (timing lives here, never in tests).

    python benchmarks/throughput.py [--repeat N]

Measures: the actor's M+1-row MC-dropout forward pass and b, a transition chunk's encode and strict
decode, a weights message's encode and decode, one learner update, and an expert query round trip
over a loopback Zenoh router.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import zenoh

from actors.expert_client import ExpertClient
from actors.policy import NumpyQNetwork
from actors.uncertainty import decision_uncertainty
from deploy.launcher import free_endpoint
from expert_service.backends import HeuristicExpert
from expert_service.service import ExpertService
from learner.ddqn import DDQN
from learner.replay import ReplayBuffer
from learner.weighting import UdwerWeighting
from protocol.codec import decode, encode
from protocol.keys import Keys
from protocol.messages import InterventionRequest, PolicyWeights, TransitionChunk
from protocol.transport import session_config, wait_alive


def per_call(fn, repeat: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - start) / repeat


def chunk(rows: int, rng: np.random.Generator) -> TransitionChunk:
    f = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return TransitionChunk(actor_id=0, seq=0, obs=f(rows, 8), action=rng.integers(0, 4, rows), reward=f(rows),
                           next_obs=f(rows, 8), terminated=np.zeros(rows, bool), truncated=np.zeros(rows, bool),
                           discount=np.full(rows, 0.97, np.float32), b=np.abs(f(rows)),
                           source=2 * (rng.random(rows) < 0.1).astype(np.int8),
                           agent_action=rng.integers(0, 4, rows), policy_version=np.zeros(rows, np.int64),
                           episode=np.zeros(rows, np.int64))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=500)
    n = parser.parse_args().repeat
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    ddqn = DDQN(8, 4, [256, 256], 0.1, 5e-4, "huber", 10.0, 250, 0)
    params = ddqn.online.export()
    policy = NumpyQNetwork(params, 0.1)
    obs = rng.normal(size=8).astype(np.float32)

    def act():
        q, q_mc = policy.mc_q_values(obs, 10, rng)
        decision_uncertainty(q_mc, int(np.argmax(q)))

    c = chunk(64, rng)
    c_bytes = encode(c)
    w = PolicyWeights(version=1, env_steps=0, updates=0, dropout=0.1, params=params, final=False)
    w_bytes = encode(w)
    replay = ReplayBuffer(100_000, 8, UdwerWeighting(0.5, 2.0, 0.3))
    for _ in range(100):
        replay.add(chunk(64, rng))
    rows = [
        ("actor: MC-dropout forward (M=10, 256-256) + b", per_call(act, n), "per env step"),
        ("codec: encode transition chunk (64 rows)", per_call(lambda: encode(c), n), f"{len(c_bytes):,} B"),
        ("codec: strict decode transition chunk", per_call(lambda: decode(c_bytes, TransitionChunk), n), ""),
        ("codec: encode weights (256-256)", per_call(lambda: encode(w), max(n // 10, 10)), f"{len(w_bytes):,} B"),
        ("codec: strict decode weights", per_call(lambda: decode(w_bytes, PolicyWeights), max(n // 10, 10)), ""),
        ("learner: sample + DDQN update (batch 128)", per_call(lambda: ddqn.update(replay.sample(128, rng)), n), ""),
    ]
    endpoint = free_endpoint()
    keys = Keys("bench")
    with zenoh.open(session_config("router", listen=[endpoint])), \
            zenoh.open(session_config("client", connect=[endpoint])) as expert_side, \
            zenoh.open(session_config("client", connect=[endpoint])) as actor_side:
        service = ExpertService(expert_side, keys, HeuristicExpert("LunarLander-v3"), "0", None)
        wait_alive(actor_side, keys.alive("expert", "0"))
        client = ExpertClient(actor_side, keys.expert_act, 2.0, 4)
        request = InterventionRequest(actor_id=0, episode=0, step=0, obs=obs, agent_action=0, b=1.0, lam=0.5, held=False,
                                      n_actions=4)
        rows.append(("expert: query round trip via router", per_call(lambda: client.ask(request), n), ""))
        client.close()
        service.close()
    width = max(len(name) for name, _, _ in rows)
    print(f"{'operation':<{width}}  {'time':>10}  note")
    for name, seconds, note in rows:
        print(f"{name:<{width}}  {seconds * 1e6:>8.1f}µs  {note}")


if __name__ == "__main__":
    main()
