"""``udwer bench``: every hot path beside its limit, measured in one process run so the ratios hold on a
noisy machine (timing lives here, never in tests).

- learner: updates/s of the hand-written update at batch 128/256/512 on one core (the real ``udwer``
  sampler and weighting on a full buffer, batches drawn 16 per call as the learner does), beside the
  FLOP limit (the same GEMMs run back to back) and beside the autograd update it replaced, measured
  in alternating rounds; again with 2 intra-op threads where the process may use 2 cores;
- the imitation baselines' update (``bc``, ``thrifty``, ``hgdagger``: cross-entropy on the expert's rows,
  drawn by their sampler), hand-written beside autograd, at the same batches on one core;
- the update with ``network.layer_norm``, with ``learner.target_tau`` and with ``learner.churn_weight``,
  each beside the default update, per CPU second on one core;
- per-message costs: the learner's ingest of one transition chunk (strict decode + write into the full
  buffer) and one credit message (encode + put); each piece the hand-written update replaced;
- transport: an intervention round trip through the real ExpertService and ExpertClient over a
  loopback router, beside the raw Zenoh query round trip; a weights broadcast from put to applied
  (decoded, policy built) in a subscriber, and its size;
- the raw env step rate with random actions, beside a real actor process's loop with 1, 8 and 32 envs
  (lanes deciding from one batched MC-dropout pass);
- scaling: short real runs through ``deploy.launcher`` with 1, 2 and 4 actors;
- the default job's time to solve (not with ``--quick``).

The bench's own Zenoh callbacks run :func:`~protocol.guard.guarded` like every role's: one that raises is
logged with its traceback and ends the bench with exit 70, not a silent wait for figures that never come.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import gymnasium as gym
import numpy as np
import torch
import zenoh
from torch import nn

from actors.core import ActorCore
from actors.expert_client import ExpertClient
from actors.lanes import Lane, step_ready
from actors.outbox import Outbox
from actors.policy import NumpyQNetwork, one_blas_thread
from deploy.launcher import Launcher, free_endpoint
from expert_service.backends import HeuristicExpert
from expert_service.service import ExpertService
from learner.ddqn import DDQN, ReferenceDDQN
from learner.imitation import ImitationPolicy, ReferenceImitation
from learner.replay import ReplayBuffer
from learner.threads import usable_cores
from protocol.bus import Inbox
from protocol.codec import decode, encode
from protocol.config import Config, load_config
from protocol.envs import facts, make_env
from protocol.guard import exit_role, guarded
from protocol.keys import Keys
from protocol.messages import Credits, InterventionRequest, PolicyWeights, TransitionChunk
from protocol.methods import DEFAULT, training, without_expert
from protocol.records import read_json_lines
from protocol.transport import ZenohBus, guarded_subscriber, session_config, wait_alive

log = logging.getLogger(__name__)

BATCHES = (128, 256, 512)
ACTOR_ENVS = (1, 8, 32)
DRAWS_PER_CALL = 16
DEFAULTS = load_config()
EXPERT_SHARE = DEFAULTS.expert_budget_steps() / DEFAULTS.learner.buffer_size
"""The expert's share of the rows of a bench buffer: a default run's, ``control.expert_budget`` expert rows
among ``learner.buffer_size`` (1,000 of 1M)."""
ENV_ID = "LunarLander-v3"
OBS_DIM, N_ACTIONS = 8, 4
IMITATION_ALGO = training("imitation")[0]
HEADER = ("hot path", "measured", "limit / baseline", "ratio")
Rows = list[tuple[str, str, str, str]]
"""Table rows: one cell per column of ``HEADER``."""


class Sizes:
    """How long and how large each measurement is: the full bench, or ``--quick`` (CI-sized)."""

    def __init__(self, quick: bool) -> None:
        self.buffer = 20_000 if quick else 1_000_000
        self.rounds = 1 if quick else 3
        self.budget_s = 0.1 if quick else 1.0
        self.round_trips = 50 if quick else 1_000
        self.env_steps = 500 if quick else 20_000
        self.draws_per_call = 2 if quick else DRAWS_PER_CALL
        self.scaling_steps = 600 if quick else 6_000
        self.learning_starts = 300 if quick else 1_000
        self.scaling_actors = (1, 2, 4)


def rate(step: Callable[[], int], budget_s: float, clock: Callable[[], float] = time.perf_counter) -> float:
    """Calls of ``step`` (each returns how many units it did) per second of ``clock`` over at least
    ``budget_s`` of it (``time.process_time``: per second of this process's CPU)."""
    step()
    done, start = 0, clock()
    while (elapsed := clock() - start) < budget_s or not done:
        done += step()
    return done / elapsed


def percentiles_ms(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds) * 1e3
    return {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99))}


# --- learner ------------------------------------------------------------------------------------

def full_replay(size: int, rng: np.random.Generator, algo: str = DEFAULT) -> ReplayBuffer:
    """A buffer of ``size`` LunarLander-shaped rows, ``EXPERT_SHARE`` of them the expert's, with the
    weighting and sampler of ``algo`` at their default knobs."""
    replay = ReplayBuffer.for_run(load_config(overrides=[f"learner.buffer_size={size}", f"run.algo={algo}"]), OBS_DIM)
    rows = min(size, 50_000)
    for seq in range(size // rows):
        replay.add(transition_chunk(rows, seq, rng))
    return replay


def transition_chunk(rows: int, seq: int, rng: np.random.Generator) -> TransitionChunk:
    def normal(*shape: int) -> np.ndarray:
        return rng.normal(size=shape).astype(np.float32)

    return TransitionChunk(
        actor_id=0, seq=seq, obs=normal(rows, OBS_DIM), action=rng.integers(0, N_ACTIONS, rows), reward=normal(rows),
        next_obs=normal(rows, OBS_DIM), terminated=rng.random(rows) < 0.01, truncated=np.zeros(rows, bool),
        discount=np.full(rows, 0.99**3, np.float32), b=np.abs(normal(rows)) + 1e-3,
        source=2 * (rng.random(rows) < EXPERT_SHARE).astype(np.int8), agent_action=rng.integers(0, N_ACTIONS, rows),
        policy_version=np.zeros(rows, np.int64), episode=np.zeros(rows, np.int64))


def bench_ingest(replay: ReplayBuffer, rows: int, sz: Sizes, out: dict) -> None:
    """The learner's cost per received chunk: strict decode, then the write into the full buffer."""
    payload = encode(transition_chunk(rows, 0, np.random.default_rng(3)))

    def ingest() -> int:
        replay.add(decode(payload, TransitionChunk))
        return 1

    out["learner_ingest_us_per_chunk"] = 1e6 / rate(ingest, sz.budget_s)
    out["chunk_rows"], out["chunk_bytes"] = rows, len(payload)


Update = TypeVar("Update", DDQN, ReferenceDDQN, ImitationPolicy, ReferenceImitation)


def make_update(cls: type[Update], cfg: Config) -> Update:
    return cls.from_config(cfg, OBS_DIM, N_ACTIONS)


def flop_per_row(sizes: list[int]) -> int:
    """Three forwards (online and target on s', online on s) and the backward (weight gradients of
    every layer, input gradients of all but the first)."""
    forward = sum(2 * a * b for a, b in zip(sizes, sizes[1:]))
    backward = 2 * forward - 2 * sizes[0] * sizes[1]
    return 3 * forward + backward


def gemm_flop_rate(sizes: list[int], rows: int, budget_s: float) -> float:
    """FLOP/s of GEMMs of the shapes one update runs, back to back on preallocated tensors, in the faster
    of two layouts: nn.Linear's (x·Wᵀ, gᵀ·x, g·W) and the update's blocks ([x, 1]·A, [x, 1]ᵀ·g, g·A[:-1]ᵀ,
    ``learner.fastnet.BlockLayout``). FLOPs are counted without the bias column."""
    layers = list(zip(sizes, sizes[1:]))
    acts, outs = [torch.randn(rows, n) for n in sizes], [torch.empty(rows, n) for n in sizes]
    weights, grads = [torch.randn(n_out, n_in) for n_in, n_out in layers], [torch.empty(n_out, n_in) for n_in, n_out in layers]
    wide_acts, wide_outs = [torch.randn(rows, n + 1) for n in sizes], [torch.empty(rows, n + 1) for n in sizes]
    blocks, block_grads = ([torch.randn(n_in + 1, n_out) for n_in, n_out in layers],
                           [torch.empty(n_in + 1, n_out) for n_in, n_out in layers])

    def linear_gemms() -> int:
        for _ in range(3):
            for i, w in enumerate(weights):
                torch.mm(acts[i], w.T, out=outs[i + 1])
        for i, w in enumerate(weights):
            torch.mm(acts[i + 1].T, acts[i], out=grads[i])
            if i:
                torch.mm(acts[i + 1], w, out=outs[i])
        return 1

    def block_gemms() -> int:
        for _ in range(3):
            for i, a in enumerate(blocks):
                torch.mm(wide_acts[i], a, out=wide_outs[i + 1][:, :-1])
        for i, a in enumerate(blocks):
            torch.mm(wide_acts[i].T, wide_acts[i + 1][:, :-1], out=block_grads[i])
            if i:
                torch.mm(wide_acts[i + 1][:, :-1], a[:-1].T, out=wide_outs[i][:, :-1])
        return 1

    return max(rate(linear_gemms, budget_s), rate(block_gemms, budget_s)) * flop_per_row(sizes) * rows


def update_pass(ddqn: DDQN, replay: ReplayBuffer, batch: int, sz: Sizes, rng: np.random.Generator) -> Callable[[], int]:
    """One sampling call's batches (``sz.draws_per_call``) through the hand-written update, as the learner runs them."""

    def one_pass() -> int:
        for b in replay.sample_many(batch, sz.draws_per_call, rng, ddqn.updates, ddqn.churn_weight > 0):
            ddqn.update(b)
        return sz.draws_per_call

    return one_pass


def learner_rates(cfg: Config, replay: ReplayBuffer, batch: int, sz: Sizes) -> dict[str, float]:
    """Best of alternating rounds: the update (16 batches per sampling call), the autograd one, and the
    FLOP/s of the update's GEMMs alone."""
    sizes = [OBS_DIM, *cfg.network.hidden, N_ACTIONS]
    rng = np.random.default_rng(1)
    fast, old = make_update(DDQN, cfg), make_update(ReferenceDDQN, cfg)
    fast_pass = update_pass(fast, replay, batch, sz, rng)

    def old_pass() -> int:
        old.update(replay.sample(batch, rng, old.updates))
        return 1

    best = {"new": 0.0, "old": 0.0, "gemm": 0.0}
    for _ in range(sz.rounds):
        torch.set_flush_denormal(True)
        best["new"] = max(best["new"], rate(fast_pass, sz.budget_s))
        best["gemm"] = max(best["gemm"], gemm_flop_rate(sizes, batch, sz.budget_s))
        torch.set_flush_denormal(False)
        best["old"] = max(best["old"], rate(old_pass, sz.budget_s))
    torch.set_flush_denormal(True)
    return best


def bench_learner(sz: Sizes, out: dict) -> None:
    cfg = load_config()
    sizes = [OBS_DIM, *cfg.network.hidden, N_ACTIONS]
    replay = full_replay(sz.buffer, np.random.default_rng(0))
    out["learner_buffer_rows"] = replay.size
    out["learner_flop_per_update"] = {str(b): flop_per_row(sizes) * b for b in BATCHES}
    bench_ingest(replay, cfg.transport.chunk_size, sz, out)
    bench_levers(cfg, replay, sz, out)
    bench_layer_norm(replay, sz, out)
    bench_update_options(replay, sz, out)
    bench_imitation(sz, out)
    for threads in (1, 2):
        if threads > usable_cores():
            continue
        torch.set_num_threads(threads)
        suffix = "" if threads == 1 else "_2threads"
        for b in BATCHES:
            rates = learner_rates(cfg, replay, b, sz)
            gemm = rates["gemm"]
            limit = gemm / (flop_per_row(sizes) * b)
            out.setdefault(f"learner_updates_per_s{suffix}", {})[str(b)] = rates["new"]
            out.setdefault(f"learner_samples_per_s{suffix}", {})[str(b)] = rates["new"] * b
            out.setdefault(f"learner_updates_per_s_old{suffix}", {})[str(b)] = rates["old"]
            out.setdefault(f"learner_flop_limit_updates_per_s{suffix}", {})[str(b)] = limit
            out.setdefault(f"learner_flop_ratio{suffix}", {})[str(b)] = rates["new"] / limit
            out.setdefault(f"matmul_gflop_s{suffix}", {})[str(b)] = gemm / 1e9
    torch.set_num_threads(1)


def bench_layer_norm(replay: ReplayBuffer, sz: Sizes, out: dict) -> None:
    """``network.layer_norm`` on beside off, in alternating rounds on one thread: the hand-written update's
    updates per second of CPU per batch size, and CPU µs of an actor process's batched MC pass for 8 envs
    (BLAS on one thread). CPU time, not wall time: on a loaded machine the time slices the process does
    not get would blur the ratio."""
    configs = {"plain": load_config(), "layer_norm": load_config(overrides=["network.layer_norm=true"])}
    rng = np.random.default_rng(2)
    out["layer_norm_updates_per_s"] = config_rates(configs, replay, sz, rng)
    obs = rng.normal(size=(8, OBS_DIM)).astype(np.float32)

    def mc_pass(cfg: Config) -> Callable[[], int]:
        policy = NumpyQNetwork(make_update(DDQN, cfg).online.export(), cfg.network.dropout, cfg.network.layer_norm)
        return lambda: (policy.mc_q_values_batch(obs, cfg.uncertainty.passes, rng), 1)[1]

    mc_us = dict.fromkeys(configs, float("inf"))
    with one_blas_thread():
        mc_passes = {name: mc_pass(cfg) for name, cfg in configs.items()}
        for _ in range(sz.rounds):
            for name, one_pass in mc_passes.items():
                mc_us[name] = min(mc_us[name], 1e6 / rate(one_pass, sz.budget_s, time.process_time))
    out["layer_norm_mc_pass_us_8_envs"] = mc_us


def config_rates(configs: dict[str, Config], replay: ReplayBuffer, sz: Sizes,
                 rng: np.random.Generator) -> dict[str, dict[str, float]]:
    """Per batch size, the hand-written update's updates per second of CPU under each of ``configs``, best of
    rounds alternating between them."""
    rates = {}
    for b in BATCHES:
        passes = {name: update_pass(make_update(DDQN, cfg), replay, b, sz, rng) for name, cfg in configs.items()}
        best = dict.fromkeys(configs, 0.0)
        for _ in range(sz.rounds):
            for name, one_pass in passes.items():
                best[name] = max(best[name], rate(one_pass, sz.budget_s, time.process_time))
        rates[str(b)] = best
    return rates


UPDATE_OPTIONS = ("learner.target_tau=0.005", "learner.churn_weight=0.1")
"""The update's options ``bench_update_options`` measures against the default update (each alone, then both)."""


def bench_update_options(replay: ReplayBuffer, sz: Sizes, out: dict) -> None:
    """Soft target updates and CHAIN's churn term (docs/DECISIONS.md) on beside off, as
    :func:`bench_layer_norm` measures LayerNorm: updates per CPU second of the hand-written update, one thread."""
    configs = {"plain": load_config(), **{option: load_config(overrides=[option]) for option in UPDATE_OPTIONS},
               "both": load_config(overrides=list(UPDATE_OPTIONS))}
    out["update_options_updates_per_s"] = config_rates(configs, replay, sz, np.random.default_rng(3))


def update_option_rows(r: dict) -> Rows:
    rows = []
    for b, rates in r["update_options_updates_per_s"].items():
        for option in (*UPDATE_OPTIONS, "both"):
            label = " and ".join(UPDATE_OPTIONS) if option == "both" else option
            rows.append((f"learner updates/CPU s, batch {b}, {label}", f"{rates[option]:,.0f}",
                         f"without {rates['plain']:,.0f}", f"{rates[option] / rates['plain']:.2f}x"))
    return rows


def imitation_rates(cfg: Config, replay: ReplayBuffer, batch: int, sz: Sizes) -> dict[str, float]:
    """Best of alternating rounds on one core: the hand-written imitation update (16 batches per sampling
    call) and the autograd one (``nn.Dropout``'s masks, denormals as torch leaves them: the learner's
    imitation update before the hand-written one)."""
    rng = np.random.default_rng(4)
    fast, old = make_update(ImitationPolicy, cfg), make_update(ReferenceImitation, cfg)

    def fast_pass() -> int:
        for b in replay.sample_many(batch, sz.draws_per_call, rng):
            fast.update(b)
        return sz.draws_per_call

    def old_pass() -> int:
        old.update(replay.sample(batch, rng))
        return 1

    best = {"new": 0.0, "old": 0.0}
    for _ in range(sz.rounds):
        torch.set_flush_denormal(True)
        best["new"] = max(best["new"], rate(fast_pass, sz.budget_s))
        torch.set_flush_denormal(False)
        best["old"] = max(best["old"], rate(old_pass, sz.budget_s))
    torch.set_flush_denormal(True)
    return best


def bench_imitation(sz: Sizes, out: dict) -> None:
    """The imitation baselines' update at each batch size, on batches their sampler draws from the
    expert's rows of a buffer (its size does not matter to that sampler: at most 100,000 rows)."""
    cfg = load_config(overrides=[f"run.algo={IMITATION_ALGO}"])
    replay = full_replay(min(sz.buffer, 100_000), np.random.default_rng(2), IMITATION_ALGO)
    out["imitation_expert_rows"] = int(replay.expert[: replay.size].sum())
    for b in BATCHES:
        rates = imitation_rates(cfg, replay, b, sz)
        out.setdefault("imitation_updates_per_s", {})[str(b)] = rates["new"]
        out.setdefault("imitation_updates_per_s_old", {})[str(b)] = rates["old"]


def bench_levers(cfg: Config, replay: ReplayBuffer, sz: Sizes, out: dict) -> None:
    """µs per batch of 128 of each piece the hand-written update replaced, beside its replacement."""
    rows = 128
    fast, old = make_update(DDQN, cfg), make_update(ReferenceDDQN, cfg)
    hidden = [torch.empty(rows, h) for h in cfg.network.hidden]
    for p in old.online.parameters():
        p.grad = torch.randn_like(p)
    fast.flat.optimizer.grad.normal_()
    rng = np.random.default_rng(5)

    def per_call_us(fn: Callable[[], object], units: int = 1) -> float:
        return 1e6 / rate(lambda: (fn(), units)[1], sz.budget_s)

    def old_step() -> None:
        nn.utils.clip_grad_norm_(old.online.parameters(), cfg.learner.grad_clip)
        old.optimizer.step()

    out["levers_us"] = {
        "masks_bernoulli": per_call_us(lambda: [h.bernoulli_(1 - cfg.network.dropout) for h in hidden]),
        "masks_sfc64_16bit": per_call_us(lambda: fast.flat.masks.draw(rows)),
        "clip_and_adam_torch": per_call_us(old_step),
        "clip_and_adam_flat": per_call_us(lambda: fast.flat.optimizer.step(1e-4)),
        "sample_one_batch": per_call_us(lambda: replay.sample(rows, rng)),
        "sample_16_per_call": per_call_us(lambda: replay.sample_many(rows, DRAWS_PER_CALL, rng), DRAWS_PER_CALL),
    }


# --- transport ----------------------------------------------------------------------------------

def round_trips(ask: Callable[[], object], n: int) -> list[float]:
    ask()
    seconds = []
    for _ in range(n):
        start = time.perf_counter()
        ask()
        seconds.append(time.perf_counter() - start)
    return seconds


def bench_transport(sz: Sizes, out: dict) -> None:
    endpoint = free_endpoint()
    keys = Keys(f"bench-{os.getpid()}")
    obs = np.zeros(OBS_DIM, np.float32)
    raw_key = f"{keys.root}/bench/raw"
    with zenoh.open(session_config("router", listen=[endpoint])), \
            zenoh.open(session_config("client", connect=[endpoint])) as server, \
            zenoh.open(session_config("client", connect=[endpoint])) as client_side:
        server_bus, client_bus = ZenohBus(server), ZenohBus(client_side)
        service = ExpertService(server_bus, keys, HeuristicExpert(ENV_ID), "0", None)
        raw = server.declare_queryable(raw_key, guarded(raw_key, lambda q: (q.reply(raw_key, b"x"), q.drop()),
                                                        exit_role, "queryable"))
        raw_token = server.liveliness().declare_token(f"{raw_key}/alive")
        try:
            wait_alive(client_side, keys.alive("expert", "0"))
            wait_alive(client_side, f"{raw_key}/alive")
            client = ExpertClient(client_bus, keys.expert_act, 2.0, N_ACTIONS)
            request = InterventionRequest(actor_id=0, episode=0, step=0, obs=obs, agent_action=0, b=1.0, lam=0.5,
                                          held=False, n_actions=N_ACTIONS)
            raw_querier = client_side.declare_querier(raw_key, timeout=2.0)
            try:
                out["intervention_rtt_ms"] = percentiles_ms(
                    round_trips(lambda: client.ask(request), sz.round_trips))
                out["zenoh_query_rtt_ms"] = percentiles_ms(
                    round_trips(lambda: list(raw_querier.get(payload=b"x")), sz.round_trips))
            finally:
                raw_querier.undeclare()
            bench_weights(server, client_side, keys, sz, out)
            bench_credit_put(server, client_side, keys, sz, out)
        finally:
            raw_token.undeclare()
            raw.undeclare()
            service.close()
            server_bus.close()
            client_bus.close()


def bench_weights(publisher_side: zenoh.Session, subscriber_side: zenoh.Session, keys: Keys, sz: Sizes,
                  out: dict) -> None:
    """Put → decoded and turned into the actor's numpy policy in a subscriber, one message at a time."""
    params = make_update(DDQN, load_config()).online.export()
    applied = threading.Event()
    arrived: list[float] = []

    def apply(msg: PolicyWeights) -> None:
        NumpyQNetwork.from_weights(msg)
        arrived.append(time.perf_counter())
        applied.set()

    sub = guarded_subscriber(subscriber_side, keys.weights, Inbox(PolicyWeights, apply).on)
    pub = publisher_side.declare_publisher(keys.weights, congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        payload = encode(PolicyWeights(version=0, env_steps=0, updates=0, dropout=0.1, params=params, final=False))
        deadline = time.monotonic() + 10.0
        while not applied.is_set() and time.monotonic() < deadline:
            pub.put(payload)
            applied.wait(0.1)
        seconds, encode_s = [], []
        for version in range(1, max(sz.round_trips // 5, 10) + 1):
            msg = PolicyWeights(version=version, env_steps=0, updates=0, dropout=0.1, params=params, final=False)
            start = time.perf_counter()
            payload = encode(msg)
            encoded = time.perf_counter()
            applied.clear()
            pub.put(payload)
            if applied.wait(5.0):
                seconds.append(arrived[-1] - encoded)
                encode_s.append(encoded - start)
        out["weights_broadcast_ms"] = percentiles_ms(seconds)
        out["weights_encode_ms"] = percentiles_ms(encode_s)
        out["weights_bytes"] = len(payload)
    finally:
        pub.undeclare()
        sub.undeclare()


def bench_credit_put(learner_side: zenoh.Session, actor_side: zenoh.Session, keys: Keys, sz: Sizes,
                     out: dict) -> None:
    """The learner's cost of one credit message (encode + put to a subscribed actor): it sends one per
    actor every ``CREDIT_INTERVAL_S``."""
    received = threading.Semaphore(0)
    sub = guarded_subscriber(actor_side, keys.credits(0), lambda _key, _payload: received.release())
    pub = learner_side.declare_publisher(keys.credits(0))
    try:
        deadline = time.monotonic() + 10.0
        while not received.acquire(timeout=0.1) and time.monotonic() < deadline:
            pub.put(b"probe")

        def put() -> int:
            pub.put(encode(Credits(actor_id=0, allowed_steps=1_000, acked_seq=10, acked_episodes=0,
                                       final_status=False)))
            return 1

        out["credit_put_us"] = 1e6 / rate(put, sz.budget_s)
    finally:
        pub.undeclare()
        sub.undeclare()


# --- env and whole runs ---------------------------------------------------------------------------

def raw_env_steps_per_s(env_id: str, steps: int) -> float:
    """``env.step`` with random actions on one core: the limit an actor's steps/s is compared with."""
    env = gym.make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def actor_steps_per_s(env_id: str, steps: int, envs: int) -> float:
    """A real training actor process's loop over ``envs`` lanes without waiting on a learner: one batched
    pass of M MC-dropout rows per lane (``step_ready``), each lane's ``ActorCore`` (b, ε, n-step rows),
    its outbox's chunking and encoding, and a Zenoh put per chunk, with BLAS on one thread as in an
    actor process; env steps of all lanes per second."""
    cfg = load_config(None, [f'run.env_id="{env_id}"', f'run.algo="{without_expert()[0]}"', f"actor.envs={envs}",
                             f"run.steps={100 * steps * envs}"])
    probe = make_env(env_id)
    obs_dim, n_actions, _ = facts(probe)
    probe.close()
    policy = NumpyQNetwork(DDQN.from_config(cfg, obs_dim, n_actions).online.export(), cfg.network.dropout,
                           cfg.network.layer_norm)
    keys = Keys(f"bench-{os.getpid()}")
    endpoint = free_endpoint()
    with one_blas_thread(), zenoh.open(session_config("router", listen=[endpoint])), \
            zenoh.open(session_config("client", connect=[endpoint])) as session:
        publishers, lanes = [], []
        for actor_id in cfg.lane_ids(0):
            chunks, summaries = (session.declare_publisher(key) for key in (keys.transitions(actor_id),
                                                                             keys.episodes(actor_id)))
            publishers += [chunks, summaries]
            core = ActorCore(cfg, actor_id, obs_dim, n_actions, None)
            core.set_policy(policy, 0)
            outbox = Outbox(actor_id, obs_dim, cfg.transport.chunk_size, chunks.put, resend_after_s=1e9,
                            send_summary=summaries.put)
            lanes.append(Lane(cfg, core, make_env(env_id), outbox))
            lanes[-1].start()
        rng = np.random.default_rng(0)
        taken, start = 0, time.perf_counter()
        while taken < steps:
            taken += len(step_ready(lanes, rng, lambda lane: True))
            for lane in lanes:
                lane.outbox.ack(lane.outbox.chunks_sent, lane.core.finished)
        elapsed = time.perf_counter() - start
        for publisher in publishers:
            publisher.undeclare()
        for lane in lanes:
            lane.env.close()
    return taken / elapsed


def steady_rates(run_dir: Path, learning_starts: int, summary: dict) -> dict[str, float]:
    """Env steps/s and learner updates/s from the learner's metrics, from learning start to the last record;
    over the whole run from the summary's totals when the records do not span any progress (a short run on a
    loaded machine may log once a second for less than two seconds of training)."""
    records = read_json_lines(run_dir / "metrics.jsonl")[0]
    live = [r for r in records if r["env_steps"] >= learning_starts and r["updates_per_s"] > 0]
    if len(live) < 2:
        live = records
    shares = {"learner_train_share": float(np.mean([r.get("train_share", 0.0) for r in live] or [0.0])),
              "learner_cpu_share": float(np.mean([r.get("cpu_share", 0.0) for r in live] or [0.0]))}
    if len(live) < 2 or live[-1]["env_steps"] == live[0]["env_steps"]:
        wall = max(summary["wall_seconds"], 1e-6)
        return {"env_steps_per_s": summary["env_steps"] / wall,
                "learner_updates_per_s": summary["learner_updates"] / wall, **shares}
    first, last = live[0], live[-1]
    span = max(last["wall_time"] - first["wall_time"], 1e-6)
    return {"env_steps_per_s": (last["env_steps"] - first["env_steps"]) / span,
            "learner_updates_per_s": (last["updates"] - first["updates"]) / span, **shares}


def launch(cfg: Config, workdir: Path, name: str) -> tuple[dict, Path]:
    run_dir = workdir / name
    summary = Launcher(cfg, f"bench-{os.getpid()}-{name}", run_dir, free_endpoint(), progress=False).run()
    if summary["status"] != "ok":
        raise RuntimeError(f"bench run {name} ended {summary['status']}: {summary.get('failure')}")
    return summary, run_dir


def bench_scaling(sz: Sizes, workdir: Path, out: dict) -> None:
    out["scaling"] = {}
    for actors in sz.scaling_actors:
        cfg = load_config(overrides=[f"run.actors={actors}", f"run.steps={sz.scaling_steps}",
                                     "run.stop_when_solved=false", "eval.episodes=1", "eval.screen_episodes=0",
                                     f"eval.every_steps={10 * sz.scaling_steps}",
                                     f"learner.learning_starts={sz.learning_starts}"])
        summary, run_dir = launch(cfg, workdir, f"scaling-{actors}")
        out["scaling"][str(actors)] = {**steady_rates(run_dir, cfg.learner.learning_starts, summary),
                                       "wall_s": summary["wall_seconds"]}


def bench_solve(workdir: Path, out: dict) -> None:
    summary, run_dir = launch(load_config(), workdir, "default")
    records = read_json_lines(run_dir / "metrics.jsonl")[0]
    out["time_to_solve_s"] = records[-1]["wall_time"] - records[0]["wall_time"]
    out["default_wall_s"] = summary["wall_seconds"]
    out["solved_at_env_steps"] = summary["solved_at_env_steps"]
    out["default_rates"] = steady_rates(run_dir, load_config().learner.learning_starts, summary)


# --- report -------------------------------------------------------------------------------------

def run_bench(quick: bool, workdir: Path) -> dict:
    sz = Sizes(quick)
    torch.set_num_threads(1)
    out: dict = {"quick": quick, "cpus": os.cpu_count(), "usable_cores": usable_cores(), "torch": torch.__version__}
    log.info("learner")
    bench_learner(sz, out)
    log.info("transport")
    bench_transport(sz, out)
    out["env_steps_per_s_raw"] = raw_env_steps_per_s(ENV_ID, sz.env_steps)
    out["actor_steps_per_s_envs"] = {str(n): actor_steps_per_s(ENV_ID, sz.env_steps, n) for n in ACTOR_ENVS}
    out["actor_ratio_envs"] = {n: r / out["env_steps_per_s_raw"] for n, r in out["actor_steps_per_s_envs"].items()}
    out["actor_steps_per_s"], out["actor_ratio"] = out["actor_steps_per_s_envs"]["1"], out["actor_ratio_envs"]["1"]
    log.info("scaling")
    bench_scaling(sz, workdir, out)
    out["time_to_solve_s"] = out["default_wall_s"] = out["solved_at_env_steps"] = None
    if not quick:
        log.info("default run")
        bench_solve(workdir, out)
    return out


def format_table(r: dict) -> str:
    rows = [HEADER]
    for suffix, label in (("", "1 thread"), ("_2threads", "2 threads")):
        for b in BATCHES:
            if f"learner_updates_per_s{suffix}" not in r:
                continue
            new, old = r[f"learner_updates_per_s{suffix}"][str(b)], r[f"learner_updates_per_s_old{suffix}"][str(b)]
            limit = r[f"learner_flop_limit_updates_per_s{suffix}"][str(b)]
            rows.append((f"learner updates/s, batch {b}, {label}", f"{new:,.0f}", f"FLOP limit {limit:,.0f}",
                         f"{100 * new / limit:.0f} %"))
            rows.append(("  autograd update (baseline)", f"{old:,.0f}", "new/old", f"{new / old:.2f}x"))
            rows.append(("  samples/s", f"{r[f'learner_samples_per_s{suffix}'][str(b)]:,.0f}",
                         f"matmul {r[f'matmul_gflop_s{suffix}'][str(b)]:.0f} GFLOP/s", ""))
    for b, rates in r["layer_norm_updates_per_s"].items():
        rows.append((f"learner updates/CPU s, batch {b}, network.layer_norm", f"{rates['layer_norm']:,.0f}",
                     f"without {rates['plain']:,.0f}", f"{rates['layer_norm'] / rates['plain']:.2f}x"))
    mc = r["layer_norm_mc_pass_us_8_envs"]
    rows.append(("actor MC pass, 8 envs, network.layer_norm", f"{mc['layer_norm']:.0f} CPU µs", f"without {mc['plain']:.0f} µs",
                 f"{mc['layer_norm'] / mc['plain']:.2f}x"))
    rows += update_option_rows(r)
    rows += imitation_rows(r)
    rtt, raw = r["intervention_rtt_ms"], r["zenoh_query_rtt_ms"]
    rows.append(("intervention round trip p50 / p99 ms", f"{rtt['p50']:.3f} / {rtt['p99']:.3f}",
                 f"zenoh query {raw['p50']:.3f} / {raw['p99']:.3f}", f"{rtt['p50'] / raw['p50']:.2f}x"))
    w = r["weights_broadcast_ms"]
    rows.append(("weights put → applied p50 / p99 ms", f"{w['p50']:.3f} / {w['p99']:.3f}",
                 f"{r['weights_bytes']:,} B, encode {r['weights_encode_ms']['p50']:.3f} ms", ""))
    lv = r["levers_us"]
    for label, before, after in (("dropout masks", "masks_bernoulli", "masks_sfc64_16bit"),
                                 ("grad clip + Adam", "clip_and_adam_torch", "clip_and_adam_flat"),
                                 ("sampling per batch", "sample_one_batch", "sample_16_per_call")):
        rows.append((f"{label}, batch 128", f"{lv[after]:.0f} µs", f"was {lv[before]:.0f} µs",
                     f"{lv[before] / lv[after]:.1f}x"))
    rows.append(("learner ingest per chunk (decode + add)", f"{r['learner_ingest_us_per_chunk']:.0f} µs",
                 f"{r['chunk_rows']} rows, {r['chunk_bytes']:,} B", ""))
    rows.append(("learner: one credit message (encode + put)", f"{r['credit_put_us']:.0f} µs", "", ""))
    for n, steps in r["actor_steps_per_s_envs"].items():
        rows.append((f"actor loop, {n} env(s) (M=10, n-step, chunks, put)", f"{steps:,.0f}/s",
                     f"raw env.step {r['env_steps_per_s_raw']:,.0f}/s", f"{100 * r['actor_ratio_envs'][n]:.0f} %"))
    for actors, s in r["scaling"].items():
        rows.append((f"run with {actors} actor(s): env steps/s", f"{s['env_steps_per_s']:,.0f}",
                     f"updates/s {s['learner_updates_per_s']:,.0f}", ""))
        rows.append(("  learner: share of time in updates / CPU share", f"{100 * s['learner_train_share']:.0f} %",
                     f"CPU {100 * s['learner_cpu_share']:.0f} %", ""))
    solve = r["time_to_solve_s"]
    rows.append(("default job: time to solve", "skipped (--quick)" if solve is None else f"{solve:.1f} s",
                 "" if solve is None else f"at {r['solved_at_env_steps']} env steps", ""))
    if solve is not None:
        d = r["default_rates"]
        rows.append(("  its learner: updates/s, share in updates", f"{d['learner_updates_per_s']:,.0f}",
                     f"{100 * d['learner_train_share']:.0f} % in updates, CPU {100 * d['learner_cpu_share']:.0f} %",
                     ""))
    return aligned(rows)


def imitation_rows(r: dict) -> list[tuple[str, str, str, str]]:
    rows = []
    for b in BATCHES:
        new, old = r["imitation_updates_per_s"][str(b)], r["imitation_updates_per_s_old"][str(b)]
        rows.append((f"imitation updates/s, batch {b}, 1 thread", f"{new:,.0f}", f"autograd {old:,.0f}",
                     f"{new / old:.2f}x"))
    return rows


def aligned(rows: list[tuple[str, str, str, str]]) -> str:
    """The rows as columns padded to their widest cell."""
    widths = [max(len(row[i]) for row in rows) for i in range(4)]
    return "\n".join("  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip() for row in rows)


def part_main(doc: str, measure: Callable[[Sizes, dict], str], rows: Callable[[dict], Rows]) -> int:
    """The command line of a script that runs one part of the bench (``benchmarks/``): ``--quick``, one
    thread, ``measure``'s figures printed as ``rows`` gives them, then the note ``measure`` returns."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short rounds on small buffers (a smoke run)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out: dict = {}
    note = measure(Sizes(args.quick), out)
    print(aligned([HEADER, *rows(out)]))
    print(f"({note}; torch {torch.__version__})")
    return 0


def main(as_json: bool, quick: bool) -> int:
    with tempfile.TemporaryDirectory(prefix="udwer-bench-") as workdir:
        result = run_bench(quick, Path(workdir))
    print(json.dumps(result, indent=2) if as_json else format_table(result))
    return 0
