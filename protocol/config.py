"""The typed run configuration: one TOML (or JSON) file of sections, plus ``section.key=value`` overrides.

Every role of a run loads the same resolved file (the launcher writes it to ``<run_dir>/config.json``),
so they agree on shapes, rates and seeds. Unknown sections or keys, wrong types and out-of-range values
raise :class:`ConfigError` naming the file and the field.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any

from protocol import cost, envs
from protocol.envs import is_lunar_lander
from protocol.methods import DEFAULT, METHODS, PART_SECTIONS, Method, method, without_expert
from protocol.records import SYNC_MODES
from protocol.schedule import linear_schedule, optional_decay

ALGOS = tuple(METHODS)
PROGRAMS = ("heuristic", "noisy")
"""The expert backends that are programs (both fly the heuristic pilot, which knows LunarLander only)."""
EXPERTS = (*PROGRAMS, "human")
FALLBACKS = ("agent", *PROGRAMS)
DELIVER = ("best", "final")
"""What a run delivers (eval.deliver): the best-evaluated weights or the final ones."""


class ConfigError(ValueError):
    """A bad configuration value; the message names the source and the field."""


def setting(default: Any, doc: str) -> Any:
    """A config field with its meaning; ``udwer config`` prints ``doc`` beside the value."""
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: list(default), metadata={"doc": doc})
    return dataclasses.field(default=default, metadata={"doc": doc})


class Section:
    """A ``[section]`` of the run config. ``check`` maps a field to what is wrong with it ("" if nothing);
    ``applies`` says whether the section matters for this run (others are not validated). A section a
    weighting or sampler reads (``protocol.methods``) applies only to the methods whose parts read it."""

    def check(self) -> dict[str, str]:
        return {}

    def applies(self, cfg: Config) -> bool:
        return True


def _in(lo: float, hi: float, value: float, open_lo: bool = False, open_hi: bool = False) -> str:
    ok = (value > lo if open_lo else value >= lo) and (value < hi if open_hi else value <= hi)
    return "" if ok else f"must be in {'(' if open_lo else '['}{lo}, {hi}{')' if open_hi else ']'}"


def _at_least(lo: float, value: float) -> str:
    return "" if value >= lo else f"must be >= {lo}"


def _positive(value: float) -> str:
    return "" if value > 0 else "must be > 0"


def _one_of(choices: tuple[str, ...], value: str) -> str:
    return "" if value in choices else f"must be one of {', '.join(choices)}"


@dataclasses.dataclass
class RunSection(Section):
    env_id: str = setting("LunarLander-v3", "gymnasium env id; discrete actions and a flat Box observation")
    algo: str = setting(DEFAULT, f"training method, one of {', '.join(METHODS)} (protocol/methods.py)")
    seed: int = setting(0, "run seed; every actor's seed is derived from it and the actor's index")
    steps: int = setting(150_000, "env steps over all training actors, at most")
    max_episodes: int = setting(0, "training episodes at most (0: no episode budget)")
    actors: int = setting(1, "training actor processes (each steps actor.envs envs)")
    stop_when_solved: bool = setting(True, "stop training once the greedy agent is judged solved")
    solve_threshold: float | None = setting(
        None, "mean greedy return over eval.episodes that counts as solved (unset: the env spec's reward_threshold)")
    guidance: list[str] = setting([], "guidance datasets of earlier runs (their runs/<id>/guidance.msgpack) whose "
                                  "expert rows are preloaded into the replay")

    def check(self) -> dict[str, str]:
        missing = [p for p in self.guidance if not Path(p).is_file()]
        return {"algo": _one_of(ALGOS, self.algo), "steps": _positive(self.steps),
                "max_episodes": _at_least(0, self.max_episodes), "actors": _in(1, 64, self.actors),
                "seed": _at_least(0, self.seed), "guidance": f"no such file: {', '.join(missing)}" if missing else ""}


@dataclasses.dataclass
class ActorSection(Section):
    """A training actor process: each of its envs is a lane, a logical actor of its own (id, journal,
    credits, share of the budgets), and their MC-dropout passes run as one batch."""

    envs: int = setting(1, "envs one actor process steps; process p hosts logical actors p*envs ... p*envs+envs-1")

    def check(self) -> dict[str, str]:
        return {"envs": _in(1, 256, self.envs)}


@dataclasses.dataclass
class NetworkSection(Section):
    hidden: list[int] = setting([256, 256], "widths of the Q-network's hidden layers")
    dropout: float = setting(0.1, "dropout rate after each hidden layer (trained with it, sampled with it: eq. 1)")
    layer_norm: bool = setting(False, "LayerNorm between each hidden layer's affine map and its ReLU (RLPD, Ball et al. "
                               "2023: the head sees bounded features, so Q extrapolates less on states the data "
                               "barely covers); its gain and shift are trained and travel with the weights")

    def check(self) -> dict[str, str]:
        return {"hidden": "" if self.hidden and all(1 <= h <= 4096 for h in self.hidden) else "must be 1..4096 per layer",
                "dropout": _in(0.0, 1.0, self.dropout, open_lo=True, open_hi=True)}


@dataclasses.dataclass
class UncertaintySection(Section):
    passes: int = setting(10, "M, the MC-dropout forward passes per decision (eq. 1)")
    scalar: str = setting("chosen", "b from the Q-vectors: 'chosen' (variance of the chosen action's Q) or 'mean' "
                          "(mean per-action variance)")
    tau_inv: float = setting(0.0, "the constant tau^-1 added to b (eq. 1b)")

    def check(self) -> dict[str, str]:
        return {"passes": _in(2, 256, self.passes), "scalar": _one_of(("chosen", "mean"), self.scalar),
                "tau_inv": _at_least(0, self.tau_inv)}


@dataclasses.dataclass
class ControlSection(Section):
    mode: str = setting("adaptive", "'fixed': the expert acts iff b >= threshold (eq. 3, the paper); 'adaptive': "
                        "lambda is a quantile of recent b that holds a decaying target rate of expert steps")
    threshold: float = setting(1.0, "the fixed lambda (mode = 'fixed')")
    rate_start: float = setting(0.3, "adaptive: target share of expert steps at the start")
    rate_end: float = setting(0.03, "adaptive: target share after rate_decay_steps")
    rate_decay_steps: int = setting(30_000, "adaptive: env steps over which the target share falls linearly")
    window: int = setting(2_000, "adaptive: recent steps whose b and expert share set lambda")
    expert_budget: int | str = setting(1_000, "expert steps over the whole run, shared by the actors (the remainder to the "
                                       "first ones); or "
                                       "seconds of a person's flying as \"<number>s\" (e.g. \"20s\"), counted at "
                                       "the run's pace: operator.pace_hz, else the env's render_fps")
    query_timeout_s: float = setting(0.5, "an expert silent this long leaves the step to the agent")
    demo_steps: int = setting(0, "the expert flies each actor's first demo_steps / actors env steps, whole episodes "
                              "from the run's start (a demonstration; part of expert_budget), before b >= lambda decides")
    until_agree: bool = setting(False, "an expert that took over (b >= lambda) keeps control, asked at every step "
                                "whatever b is, until the agent proposes the action the expert takes")
    agree_window: int = setting(0, "adaptive: the target share is scaled by 1 - a, a the share of the last "
                                "agree_window expert steps at which the agent proposed the expert's action (0: off)")

    def applies(self, cfg: Config) -> bool:
        return cfg.method.uses_expert

    def check(self) -> dict[str, str]:
        return {"mode": _one_of(("fixed", "adaptive"), self.mode), "threshold": _at_least(0, self.threshold),
                "rate_start": _in(0, 1, self.rate_start), "rate_end": _in(0, 1, self.rate_end),
                "rate_decay_steps": _at_least(0, self.rate_decay_steps), "window": _at_least(10, self.window),
                "expert_budget": cost.budget_problem(self.expert_budget), "query_timeout_s": _positive(self.query_timeout_s),
                "agree_window": _in(0, 100_000, self.agree_window), "demo_steps": _at_least(0, self.demo_steps)}


@dataclasses.dataclass
class ExplorationSection(Section):
    eps_start: float = setting(0.3, "epsilon of epsilon-greedy on the agent's steps at the start")
    eps_end: float = setting(0.02, "epsilon after eps_decay_steps")
    eps_decay_steps: int = setting(20_000, "env steps over which epsilon falls linearly")
    eps_final: float = setting(0.0, "a second fall after eps_decay_steps: from eps_end to this ...")
    eps_final_steps: int = setting(80_000, "... over this many more env steps (0: epsilon stays eps_end; "
                                   "docs/DECISIONS.md)")

    def check(self) -> dict[str, str]:
        return {"eps_start": _in(0, 1, self.eps_start), "eps_end": _in(0, 1, self.eps_end),
                "eps_decay_steps": _at_least(0, self.eps_decay_steps), "eps_final": _in(0, 1, self.eps_final),
                "eps_final_steps": _at_least(0, self.eps_final_steps)}

    def epsilon(self, t: int) -> float:
        """ε at global env step ``t``: eps_start to eps_end over eps_decay_steps, then to eps_final over
        eps_final_steps (if any)."""
        if t < self.eps_decay_steps:
            return linear_schedule(self.eps_start, self.eps_end, self.eps_decay_steps, t)
        return optional_decay(self.eps_end, self.eps_final, self.eps_final_steps, t - self.eps_decay_steps)


@dataclasses.dataclass
class ExpertSection(Section):
    backend: str = setting("heuristic", f"who answers intervention requests: {', '.join(EXPERTS)} (a person at "
                           "the page of [operator])")
    delay_steps: int = setting(5, "noisy: reaction delay, in steps of the same episode")
    wrong_rate: float = setting(0.1, "noisy: probability of a wrong action")

    def applies(self, cfg: Config) -> bool:
        return cfg.method.uses_expert

    def check(self) -> dict[str, str]:
        return {"backend": _one_of(EXPERTS, self.backend), "delay_steps": _at_least(0, self.delay_steps),
                "wrong_rate": _in(0, 1, self.wrong_rate)}


@dataclasses.dataclass
class OperatorSection(Section):
    """The human expert backend (expert.backend = "human"): a person at a browser page."""

    http: str = setting("127.0.0.1:8765", "HOST:PORT of the page and its WebSocket; any host but loopback requires "
                        "the token printed at start in the page's URL")
    offer_timeout_s: float = setting(3.0, "how long a request waits for the person before the fallback answers it")
    fallback: str = setting("agent", f"who answers a request the person does not take: {', '.join(FALLBACKS)} "
                            "(the agent's own action, or a program configured as in [expert])")
    lease_ms: float = setting(150.0, "the page's heartbeat lease: no input this long and the person's keys stop "
                              "acting and the flown actor waits for the page (after 1 s of silence, or at once "
                              "when the page closes, the agent takes it back)")
    min_hold_s: float = setting(1.0, "a person who took a request keeps control at least this long before b < lambda "
                                "hands it back")
    pace_hz: float = setting(0.0, "steps per second of an actor a person flies (0: the env's render_fps)")
    state_every_s: float = setting(0.5, "how often the operator state is re-published to the actors (and on change)")

    def applies(self, cfg: Config) -> bool:
        return cfg.method.uses_expert and cfg.expert.backend == "human"

    def check(self) -> dict[str, str]:
        host, sep, port = self.http.rpartition(":")
        return {
            "http": "" if sep and host and port.isdigit() and 0 <= int(port) < 65536 else "must be HOST:PORT",
            "offer_timeout_s": _positive(self.offer_timeout_s), "fallback": _one_of(FALLBACKS, self.fallback),
            "lease_ms": _in(20, 10_000, self.lease_ms), "min_hold_s": _at_least(0, self.min_hold_s),
            "pace_hz": _in(0, 1000, self.pace_hz), "state_every_s": _in(0, 5, self.state_every_s, open_lo=True),
        }


@dataclasses.dataclass
class LearnerSection(Section):
    """``gamma`` and ``n_step`` are also read by the actors, which form the n-step returns."""

    lr: float = setting(5e-4, "Adam's learning rate at the start")
    lr_end_ratio: float = setting(0.2, "the learning rate falls linearly to lr * lr_end_ratio ...")
    lr_decay_updates: int = setting(500_000, "... over this many updates (0: constant)")
    gamma: float = setting(0.99, "discount factor")
    n_step: int = setting(3, "n of the n-step returns formed in the actors")
    batch_size: int = setting(128, "transitions per update")
    buffer_size: int = setting(1_000_000, "replay capacity in transitions (a ring: the oldest are overwritten, "
                               "the expert's last)")
    protected_expert_share: float = setting(
        0.5, "the full ring writes over the agent's rows only, passing over the expert's, while these are fewer than "
        "this share of buffer_size (beyond it, over every row in turn); 0: a plain ring, the expert's rows overwritten "
        "like any (docs/DECISIONS.md)")
    learning_starts: int = setting(1_000, "transitions stored before the first update")
    pretrain_updates: int = setting(0, "updates run at once when the replay first holds learning_starts rows (DQfD's "
                                    "pre-training on a demonstration: control.demo_steps, or --guidance), beside the "
                                    "replay ratio's")
    target_update_every: int = setting(250, "updates between copies of the online network into the target (with "
                                       "target_tau = 0)")
    target_tau: float = setting(0.0, "soft target updates: after every update the target moves this share of the way "
                                "to the online network, theta' <- (1 - tau) theta' + tau theta (DDPG, SAC, RLPD; "
                                "target_update_every is then not used); 0: off, the hard copy (docs/DECISIONS.md). The imitation "
                                "baselines have no target network")
    churn_weight: float = setting(0.0, "CHAIN's value-churn reduction (Tang & Berseth 2024): the loss adds this times "
                                  "the mean of (Q(s, a) - Q_prev(s, a))^2 over a second batch_size rows drawn "
                                  "uniformly from the replay and every action, Q_prev the online network before the "
                                  "last update, dropout off in both; 0: off (docs/DECISIONS.md). The imitation baselines have no "
                                  "Q-values and ignore it")
    updates_per_insert: float = setting(2.0, "replay ratio: updates per stored transition (the rate limiter)")
    tolerance: int = setting(500, "transitions the actors may run ahead of the replay ratio")
    weights_every: int = setting(50, "updates between weight broadcasts")
    loss: str = setting("huber", "per-sample TD loss of eq. 6: 'huber' or 'mse' (the paper)")
    grad_clip: float = setting(10.0, "max global gradient norm")
    checkpoint_every: int = setting(10_000, "updates between checkpoints of the whole learner (replay included)")
    log_sync: str = setting("fsync", "how the log of chunks since the last checkpoint is made durable before they "
                            "are acknowledged: 'fsync' (survives a power cut) or 'flush' (to the OS: survives "
                            "any crash of the process)")
    threads: int = setting(0, "the learner's torch intra-op threads; 0: decided from the machine (a second "
                           "thread only when the actors, services and load already there leave a whole core idle)")

    def check(self) -> dict[str, str]:
        return {
            "threads": _in(0, 64, self.threads), "lr": _positive(self.lr),
            "lr_end_ratio": _in(0, 1, self.lr_end_ratio, open_lo=True),
            "lr_decay_updates": _at_least(0, self.lr_decay_updates), "gamma": _in(0, 1, self.gamma),
            "n_step": _in(1, 100, self.n_step), "batch_size": _at_least(1, self.batch_size),
            "buffer_size": _at_least(self.batch_size, self.buffer_size),
            "protected_expert_share": _in(0, 1, self.protected_expert_share, open_hi=True),
            "learning_starts": _at_least(self.batch_size, self.learning_starts),
            "pretrain_updates": _at_least(0, self.pretrain_updates),
            "target_update_every": _at_least(1, self.target_update_every),
            "target_tau": _in(0, 1, self.target_tau), "churn_weight": _at_least(0, self.churn_weight),
            "updates_per_insert": _positive(self.updates_per_insert),
            "tolerance": "" if self.updates_per_insert <= 0
            or self.tolerance > math.ceil(1 / self.updates_per_insert) + self.n_step
            else "must exceed ceil(1 / updates_per_insert) + n_step, or actors and learner wait on each other",
            "weights_every": _at_least(1, self.weights_every), "loss": _one_of(("huber", "mse"), self.loss),
            "grad_clip": _positive(self.grad_clip), "checkpoint_every": _at_least(1, self.checkpoint_every),
            "log_sync": _one_of(SYNC_MODES, self.log_sync),
        }


@dataclasses.dataclass
class ImitationSection(Section):
    """DQfD's large-margin term on the expert's rows, for every method with an expert."""

    margin: float = setting(0.8, "margin l(a_E, a) for actions other than the expert's")
    weight: float = setting(1.0, "scale of the imitation term beside the TD loss (0: off)")
    q_filter: bool = setting(False, "the Q-filter (Nair et al. 2018): the term applies to an expert row only where "
                             "Q(s, a_E) >= max_a Q(s, a) - filter_tolerance, and udwer's expert_share is scaled by the "
                             "trust, the running share of expert rows that pass (measured and logged either way)")
    filter_tolerance: float = setting(0.8, "how far below the critic's best action the expert's may be rated and "
                                      "still pass the Q-filter")
    filter_below: float = setting(0.0, "with q_filter off, the Q-filter comes on for the rest of the run once the "
                                  "trust falls below this (0: never; docs/DECISIONS.md)")
    trust_horizon: int = setting(1_000, "updates over which the trust (share of expert rows passing) is averaged")

    def applies(self, cfg: Config) -> bool:
        return cfg.method.imitation

    def check(self) -> dict[str, str]:
        return {"margin": _at_least(0, self.margin), "weight": _at_least(0, self.weight),
                "filter_tolerance": _at_least(0, self.filter_tolerance),
                "filter_below": _in(0, 1, self.filter_below),
                "trust_horizon": _at_least(1, self.trust_horizon)}


@dataclasses.dataclass
class UdwerSection(Section):
    """The ``udwer`` weighting and its expert-share sampler (docs/DECISIONS.md)."""

    alpha: float = setting(0.5, "machine rows weigh (b / geometric-mean b)^-alpha")
    clip: float = setting(2.0, "machine weights are clipped to [1/clip, clip]")
    expert_share: float = setting(0.5, "at least this share of every batch (and its weight) is expert rows (RLPD's "
                                  "half-expert batches; 0.3 before issue 20's paired-seed measurement) ...")
    share_end_ratio: float = setting(1.0, "... falling linearly to expert_share * share_end_ratio ...")
    share_decay_updates: int = setting(0, "... over this many updates (0: constant; docs/DECISIONS.md) ...")
    share_decay_start: int = setting(0, "... once this many updates have run at the full share")

    def check(self) -> dict[str, str]:
        return {"alpha": _in(0, 2, self.alpha), "clip": _at_least(1, self.clip),
                "expert_share": _in(0, 1, self.expert_share, open_hi=True),
                "share_end_ratio": _in(0, 1, self.share_end_ratio),
                "share_decay_updates": _at_least(0, self.share_decay_updates),
                "share_decay_start": _at_least(0, self.share_decay_start)}


@dataclasses.dataclass
class PhilSection(Section):
    """The ``phil`` baseline's prioritised replay (priority |delta| + the expert's Q-advantage bonus)."""

    alpha: float = setting(0.6, "priority exponent")
    beta: float = setting(0.4, "importance-sampling exponent at the start, rising to 1 ...")
    beta_steps: int = setting(100_000, "... over this many updates")
    eps: float = setting(0.01, "priority floor")
    adv_clip: float = setting(5.0, "bound on the expert rows' Q-advantage bonus")

    def check(self) -> dict[str, str]:
        return {"alpha": _in(0, 1, self.alpha), "beta": _in(0, 1, self.beta),
                "beta_steps": _at_least(0, self.beta_steps), "eps": _positive(self.eps),
                "adv_clip": _positive(self.adv_clip)}


@dataclasses.dataclass
class BcSection(Section):
    """The ``bc`` baseline: a demonstration, then imitation of it, and no other step of the env."""

    steps: int = setting(1_000, "expert steps the demonstration flies: whole episodes from the run's start, the last "
                         "one cut at this count (shared by the actors; at most run.steps)")
    updates: int = setting(3_000, "gradient steps of the imitation once the whole demonstration is in the replay")

    def check(self) -> dict[str, str]:
        return {"steps": _at_least(1, self.steps), "updates": _at_least(1, self.updates)}


@dataclasses.dataclass
class EvalSection(Section):
    every_steps: int = setting(2_500, "env steps between greedy evaluations")
    episodes: int = setting(100, "episodes of a full evaluation (the one that can declare the task solved)")
    screen_episodes: int = setting(10, "episodes of the screen that must reach the threshold first (0: none)")
    deliver: str = setting("best", "the policy a run delivers and its final evaluation plays: 'best', the weights "
                           "of the highest full evaluation (the final weights' own included), played again on fresh "
                           "episodes and kept in checkpoints/best.ckpt; 'final', the final weights "
                           "(docs/DECISIONS.md)")

    def is_candidate(self, episodes: int, final: bool) -> bool:
        """Whether an evaluation of ``episodes`` episodes (``final``: the run's final one) is a candidate for
        the policy the run delivers: a full one, not the final, with ``deliver = "best"``. The evaluator
        chooses among them and the learner keeps their weights, so both ask this."""
        return self.deliver == "best" and not final and episodes >= self.episodes

    def check(self) -> dict[str, str]:
        return {"every_steps": _at_least(1, self.every_steps), "episodes": _at_least(1, self.episodes),
                "screen_episodes": _in(0, self.episodes, self.screen_episodes),
                "deliver": _one_of(DELIVER, self.deliver)}


@dataclasses.dataclass
class TransportSection(Section):
    chunk_size: int = setting(64, "transitions per chunk sent to the learner")
    resend_after_s: float = setting(5.0, "what must arrive (a chunk, an episode summary, an evaluation, the final "
                                     "weights) is sent again while not acknowledged this long")
    metrics_every_s: float = setting(1.0, "seconds between metrics messages of each role")
    startup_timeout_s: float = setting(120.0, "how long a role waits for the learner, or the launcher for a role")
    learner_gone_s: float = setting(60.0, "an actor without a learner this long fails")
    drain_timeout_s: float = setting(120.0, "how long a finishing actor resends chunks the learner has not acknowledged")
    departure_grace_s: float = setting(15.0, "an actor gone this long counts as finished (a router outage is shorter)")
    final_eval_timeout_s: float = setting(900.0, "how long the learner waits for the final evaluation")
    inbox_size: int = setting(1024, "messages the learner holds between its Zenoh callbacks and its loop; a chunk "
                              "arriving at a full inbox is dropped, counted, and resent by its actor")

    def check(self) -> dict[str, str]:
        seconds = {f.name: _positive(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name.endswith("_s")}
        return {"chunk_size": _in(1, 4096, self.chunk_size), "inbox_size": _in(16, 1 << 20, self.inbox_size),
                **seconds}


@dataclasses.dataclass
class Config:
    run: RunSection = dataclasses.field(default_factory=RunSection)
    actor: ActorSection = dataclasses.field(default_factory=ActorSection)
    network: NetworkSection = dataclasses.field(default_factory=NetworkSection)
    uncertainty: UncertaintySection = dataclasses.field(default_factory=UncertaintySection)
    control: ControlSection = dataclasses.field(default_factory=ControlSection)
    exploration: ExplorationSection = dataclasses.field(default_factory=ExplorationSection)
    expert: ExpertSection = dataclasses.field(default_factory=ExpertSection)
    learner: LearnerSection = dataclasses.field(default_factory=LearnerSection)
    imitation: ImitationSection = dataclasses.field(default_factory=ImitationSection)
    udwer: UdwerSection = dataclasses.field(default_factory=UdwerSection)
    phil: PhilSection = dataclasses.field(default_factory=PhilSection)
    bc: BcSection = dataclasses.field(default_factory=BcSection)
    eval: EvalSection = dataclasses.field(default_factory=EvalSection)
    transport: TransportSection = dataclasses.field(default_factory=TransportSection)
    operator: OperatorSection = dataclasses.field(default_factory=OperatorSection)

    @property
    def method(self) -> Method:
        return method(self.run.algo)

    def uses(self, section: str) -> bool:
        """Whether the section called ``section`` matters for this run's method and setup."""
        return (section not in PART_SECTIONS or section in self.method.sections) and getattr(self, section).applies(self)

    @property
    def logical_actors(self) -> int:
        """Training actors as the learner counts them: every env of every actor process."""
        return self.run.actors * self.actor.envs

    @property
    def step_budget(self) -> int:
        """Env steps over all training actors: ``run.steps``, at most the demonstration of a method that
        only flies one (``bc``)."""
        return min(self.run.steps, self.bc.steps) if self.method.query == "demo" else self.run.steps

    @property
    def demonstration(self) -> tuple[int, int]:
        """(env steps the expert flies from the run's start, updates run at once when they are all in):
        ``[bc]`` for a method that only flies a demonstration, else ``control.demo_steps`` and
        ``learner.pretrain_updates`` (DQfD)."""
        if self.method.query == "demo":
            return self.step_budget, self.bc.updates
        return self.control.demo_steps, self.learner.pretrain_updates

    @property
    def learning_starts(self) -> int:
        """Rows stored before the first update: ``learner.learning_starts``, and not before a demonstration
        is all in (``bc``'s, however short, is the whole run: learning starts right after it)."""
        demo_steps = self.demonstration[0]
        return demo_steps if self.method.query == "demo" else max(self.learner.learning_starts, demo_steps)

    def flying_pace(self, render_fps: float) -> float:
        """Steps per second a person flies this run at (the unit of a budget given in seconds)."""
        return cost.flying_pace(self.operator.pace_hz, render_fps)

    def expert_budget_steps(self) -> int:
        """``control.expert_budget`` in env steps; given in seconds, at :meth:`flying_pace` of the env."""
        budget = self.control.expert_budget
        if isinstance(budget, int):
            return budget
        return cost.budget_steps(budget, self.flying_pace(envs.env_facts(self.run.env_id).render_fps))

    def expert_budget_share(self, actor_id: int) -> int:
        """Logical actor ``actor_id``'s share of :meth:`expert_budget_steps`, the one it counts its expert
        steps against: the budget split over every lane, the remainder to the first (the shares add up
        to the budget)."""
        n, budget = self.logical_actors, self.expert_budget_steps()
        return budget // n + (1 if actor_id < budget % n else 0)

    def lane_ids(self, process: int) -> range:
        """The logical actor ids actor process ``process`` hosts."""
        return range(process * self.actor.envs, (process + 1) * self.actor.envs)

    def actor_seed(self, actor_id: int) -> int:
        """Seed of actor ``actor_id``, derived from the run seed (evaluation actor: id -1)."""
        return (self.run.seed * 1_000_003 + 7919 * (actor_id + 2)) % (2**31 - 1)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _coerce(source: str, field: str, expected: Any, value: Any) -> Any:
    origin = typing.get_origin(expected)
    if origin in (typing.Union, types.UnionType):
        choices = [t for t in typing.get_args(expected) if t is not type(None)]
        if len(choices) > 1:
            for choice in choices:
                try:
                    return _coerce(source, field, choice, value)
                except ConfigError:
                    pass
            names = " or ".join(getattr(t, "__name__", str(t)) for t in choices)
            raise ConfigError(f"{source}: {field}: expected {names}, got {value!r}")
        (expected,) = choices
        origin = typing.get_origin(expected)
    if origin is list:
        (item,) = typing.get_args(expected)
        if not isinstance(value, list):
            raise ConfigError(f"{source}: {field}: expected a list, got {value!r}")
        return [_coerce(source, f"{field}[{i}]", item, v) for i, v in enumerate(value)]
    ok = {
        int: isinstance(value, int) and not isinstance(value, bool),
        float: isinstance(value, (int, float)) and not isinstance(value, bool),
        bool: isinstance(value, bool),
        str: isinstance(value, str),
    }
    if not ok[expected]:
        raise ConfigError(f"{source}: {field}: expected {expected.__name__}, got {value!r}")
    return float(value) if expected is float else value


def _apply(cfg: Config, source: str, section: str, key: str, value: Any) -> None:
    sections = {f.name: f for f in dataclasses.fields(Config)}
    if section not in sections:
        raise ConfigError(f"{source}: unknown section [{section}] (known: {', '.join(sections)})")
    target = getattr(cfg, section)
    hints = typing.get_type_hints(type(target))
    if key not in hints:
        raise ConfigError(f"{source}: unknown key {section}.{key} (known: {', '.join(hints)})")
    optional = type(None) in typing.get_args(hints[key])
    if value is None and not optional:
        raise ConfigError(f"{source}: {section}.{key}: expected a value, got null")
    setattr(target, key, None if value is None else _coerce(source, f"{section}.{key}", hints[key], value))


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _validate(cfg: Config, source: str) -> None:
    """Check the run section first (it names the method), then every section that applies."""
    sections = [f.name for f in dataclasses.fields(Config)]
    for name in sections:
        section = getattr(cfg, name)
        if name != "run" and not cfg.uses(name):
            continue
        for key, problem in section.check().items():
            if problem:
                raise ConfigError(f"{source}: {name}.{key} = {getattr(section, key)!r}: {problem}")
    if cfg.actor.envs > 1 and cfg.method.uses_expert and cfg.expert.backend == "human":
        raise ConfigError(f"{source}: actor.envs = {cfg.actor.envs}: a person as the expert (expert.backend = "
                          "\"human\") flies one env per actor process; use actor.envs = 1 and more run.actors")
    if cfg.learner.buffer_size < cfg.transport.chunk_size:
        raise ConfigError(f"{source}: learner.buffer_size = {cfg.learner.buffer_size}: must be >= transport.chunk_size")
    program = ("operator.fallback", cfg.operator.fallback) if cfg.expert.backend == "human" else (
        "expert.backend", cfg.expert.backend)
    pilot_needed = cfg.method.uses_expert and program[1] in PROGRAMS
    for needed, what in ((pilot_needed, f"{program[0]} = {program[1]!r} (the heuristic pilot)"),
                         (cfg.method.query == "watch", f"run.algo = {cfg.run.algo!r} (its danger test)")):
        if needed and not is_lunar_lander(cfg.run.env_id):
            raise ConfigError(f"{source}: run.env_id = {cfg.run.env_id!r}: {what} knows LunarLander only; "
                              f"use a method without an expert (run.algo = {' or '.join(map(repr, without_expert()))}) "
                              "for other envs")


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Embedded defaults, then the file at ``path`` (``.toml`` or ``.json``), then ``section.key=value``."""
    cfg = Config()
    if path is not None:
        path = Path(path)
        try:
            text = path.read_text()
            data = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{path}: cannot read config: {exc}") from exc
        for section, values in data.items():
            if not isinstance(values, dict):
                raise ConfigError(f"{path}: {section}: expected a [section] table")
            for key, value in values.items():
                _apply(cfg, str(path), section, key, value)
    for item in overrides:
        name, sep, text = item.partition("=")
        section, dot, key = name.strip().partition(".")
        if not sep or not dot:
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        _apply(cfg, "--set", section, key, _parse_value(text.strip()))
    _validate(cfg, (str(path) if path is not None else "defaults") + (" with --set overrides" if overrides else ""))
    return cfg


def save_config(cfg: Config, path: str | Path) -> None:
    Path(path).write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True))


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(value) if isinstance(value, str) else repr(value)


def to_toml(cfg: Config) -> str:
    """The resolved config as TOML, each field under a comment with its meaning and default; sections
    that do not apply to the run's method are marked so. Loading the output gives ``cfg`` again."""
    default = Config()
    lines = [f"# udwer run config: method {cfg.run.algo!r} ({cfg.method.summary})"]
    for section_field in dataclasses.fields(Config):
        section = getattr(cfg, section_field.name)
        lines.append("")
        if section.__doc__ and not section.__doc__.startswith(type(section).__name__ + "("):
            lines.append(f"# {' '.join(section.__doc__.split())}")
        if section_field.name != "run" and not cfg.uses(section_field.name):
            lines.append(f"# (not used by method {cfg.run.algo!r})")
        lines.append(f"[{section_field.name}]")
        for f in dataclasses.fields(section):
            value, base = getattr(section, f.name), getattr(getattr(default, section_field.name), f.name)
            shown = "unset" if base is None else _toml_value(base)
            lines.append(f"# {f.metadata['doc']} (default: {shown})")
            lines.append(f"{f.name} = {_toml_value(value)}" if value is not None else f"# {f.name} =")
    return "\n".join(lines) + "\n"
