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
import typing
from pathlib import Path
from typing import Any

ALGOS = ("udwer", "eq5", "uniform", "phil", "ddqn")
EXPERTS = ("heuristic", "noisy", "human")
FALLBACKS = ("agent", "heuristic", "noisy")


class ConfigError(ValueError):
    """A bad configuration value; the message names the source and the field."""


@dataclasses.dataclass
class RunSection:
    env_id: str = "LunarLander-v3"
    algo: str = "udwer"
    seed: int = 0
    steps: int = 150_000
    max_episodes: int = 0
    actors: int = 1
    stop_when_solved: bool = True
    solve_threshold: float = 200.0

    def check(self) -> dict[str, str]:
        return {
            "algo": "" if self.algo in ALGOS else f"must be one of {ALGOS}",
            "steps": "" if self.steps > 0 else "must be > 0",
            "max_episodes": "" if self.max_episodes >= 0 else "must be >= 0 (0: no episode budget)",
            "actors": "" if 1 <= self.actors <= 64 else "must be in 1..64",
            "seed": "" if self.seed >= 0 else "must be >= 0",
        }


@dataclasses.dataclass
class NetworkSection:
    hidden: list[int] = dataclasses.field(default_factory=lambda: [256, 256])
    dropout: float = 0.1

    def check(self) -> dict[str, str]:
        return {
            "hidden": "" if self.hidden and all(1 <= h <= 4096 for h in self.hidden) else "must be 1..4096 per layer",
            "dropout": "" if 0.0 < self.dropout < 1.0 else "must be in (0, 1) for MC-dropout",
        }


@dataclasses.dataclass
class UncertaintySection:
    passes: int = 10
    scalar: str = "chosen"
    tau_inv: float = 0.0

    def check(self) -> dict[str, str]:
        return {
            "passes": "" if 2 <= self.passes <= 256 else "must be in 2..256",
            "scalar": "" if self.scalar in ("chosen", "mean") else "must be 'chosen' or 'mean'",
            "tau_inv": "" if self.tau_inv >= 0 else "must be >= 0",
        }


@dataclasses.dataclass
class ControlSection:
    mode: str = "adaptive"
    threshold: float = 1.0
    rate_start: float = 0.3
    rate_end: float = 0.03
    rate_decay_steps: int = 30_000
    window: int = 2_000
    expert_budget: int = 7_500
    query_timeout_s: float = 0.5

    def check(self) -> dict[str, str]:
        return {
            "mode": "" if self.mode in ("fixed", "adaptive") else "must be 'fixed' or 'adaptive'",
            "threshold": "" if self.threshold >= 0 else "must be >= 0",
            "rate_start": "" if 0 <= self.rate_start <= 1 else "must be in [0, 1]",
            "rate_end": "" if 0 <= self.rate_end <= 1 else "must be in [0, 1]",
            "rate_decay_steps": "" if self.rate_decay_steps >= 0 else "must be >= 0",
            "window": "" if self.window >= 10 else "must be >= 10",
            "expert_budget": "" if self.expert_budget >= 0 else "must be >= 0",
            "query_timeout_s": "" if self.query_timeout_s > 0 else "must be > 0",
        }


@dataclasses.dataclass
class ExplorationSection:
    eps_start: float = 0.3
    eps_end: float = 0.02
    eps_decay_steps: int = 20_000

    def check(self) -> dict[str, str]:
        return {
            "eps_start": "" if 0 <= self.eps_start <= 1 else "must be in [0, 1]",
            "eps_end": "" if 0 <= self.eps_end <= 1 else "must be in [0, 1]",
            "eps_decay_steps": "" if self.eps_decay_steps >= 0 else "must be >= 0",
        }


@dataclasses.dataclass
class ExpertSection:
    backend: str = "heuristic"
    delay_steps: int = 5
    wrong_rate: float = 0.1

    def check(self) -> dict[str, str]:
        return {
            "backend": "" if self.backend in EXPERTS else f"must be one of {EXPERTS}",
            "delay_steps": "" if self.delay_steps >= 0 else "must be >= 0",
            "wrong_rate": "" if 0 <= self.wrong_rate <= 1 else "must be in [0, 1]",
        }


@dataclasses.dataclass
class OperatorSection:
    """The human expert backend (``expert.backend = "human"``): a person at a browser page."""

    http: str = "127.0.0.1:8765"
    """HOST:PORT the page and its WebSocket are served on; any host but loopback requires the token
    printed at start in the page's URL."""
    offer_timeout_s: float = 3.0
    """How long a request waits for the person to take it before the fallback answers it."""
    fallback: str = "agent"
    """Who answers a request the person does not take: "agent" (the agent's own action) or a program
    ("heuristic", "noisy", as in [expert])."""
    lease_ms: float = 150.0
    """The page's heartbeat lease: no input for this long and the person's control ends at once."""
    min_hold_s: float = 1.0
    """A person who took a request keeps control at least this long before b < λ hands it back."""
    pace_hz: float = 0.0
    """Steps per second of an actor a person flies; 0: the env's render_fps (50 for LunarLander)."""
    state_every_s: float = 0.5
    """How often the operator state is re-published to the actors (also on every change)."""

    def check(self) -> dict[str, str]:
        host, sep, port = self.http.rpartition(":")
        return {
            "http": "" if sep and host and port.isdigit() and 0 <= int(port) < 65536 else "must be HOST:PORT",
            "offer_timeout_s": "" if self.offer_timeout_s > 0 else "must be > 0",
            "fallback": "" if self.fallback in FALLBACKS else f"must be one of {FALLBACKS}",
            "lease_ms": "" if 20 <= self.lease_ms <= 10_000 else "must be in 20..10000",
            "min_hold_s": "" if self.min_hold_s >= 0 else "must be >= 0",
            "pace_hz": "" if 0 <= self.pace_hz <= 1000 else "must be in 0..1000 (0: the env's render_fps)",
            "state_every_s": "" if 0 < self.state_every_s <= 5 else "must be in (0, 5]",
        }


@dataclasses.dataclass
class LearnerSection:
    """Training settings; ``gamma`` and ``n_step`` are also read by the actors, which form the returns.

    ``margin_weight`` scales the large-margin imitation term on expert rows (every method with an
    expert; 0 turns it off). The learning rate falls linearly from ``lr`` to ``lr · lr_end_ratio`` over
    ``lr_decay_updates`` learner updates (0: constant). ``per_*`` (prioritised replay) and
    ``phil_adv_clip`` apply to ``phil`` only.
    """

    lr: float = 5e-4
    lr_end_ratio: float = 0.2
    lr_decay_updates: int = 500_000
    gamma: float = 0.99
    n_step: int = 3
    batch_size: int = 128
    buffer_size: int = 1_000_000
    learning_starts: int = 1_000
    target_update_every: int = 250
    updates_per_insert: float = 1.0
    tolerance: int = 500
    weights_every: int = 50
    loss: str = "huber"
    grad_clip: float = 10.0
    udwer_alpha: float = 0.5
    udwer_clip: float = 2.0
    udwer_human_share: float = 0.3
    checkpoint_every: int = 10_000
    per_alpha: float = 0.6
    per_beta: float = 0.4
    per_beta_steps: int = 100_000
    per_eps: float = 0.01
    margin: float = 0.8
    margin_weight: float = 1.0
    phil_adv_clip: float = 5.0

    def check(self) -> dict[str, str]:
        return {
            "per_alpha": "" if 0 <= self.per_alpha <= 1 else "must be in [0, 1]",
            "per_beta": "" if 0 <= self.per_beta <= 1 else "must be in [0, 1]",
            "per_beta_steps": "" if self.per_beta_steps >= 0 else "must be >= 0",
            "per_eps": "" if self.per_eps > 0 else "must be > 0",
            "margin": "" if self.margin >= 0 else "must be >= 0",
            "margin_weight": "" if self.margin_weight >= 0 else "must be >= 0",
            "phil_adv_clip": "" if self.phil_adv_clip > 0 else "must be > 0",
            "lr": "" if self.lr > 0 else "must be > 0",
            "lr_end_ratio": "" if 0 < self.lr_end_ratio <= 1 else "must be in (0, 1]",
            "lr_decay_updates": "" if self.lr_decay_updates >= 0 else "must be >= 0",
            "gamma": "" if 0 <= self.gamma <= 1 else "must be in [0, 1]",
            "n_step": "" if 1 <= self.n_step <= 100 else "must be in 1..100",
            "batch_size": "" if self.batch_size >= 1 else "must be >= 1",
            "buffer_size": "" if self.buffer_size >= self.batch_size else "must be >= batch_size",
            "learning_starts": "" if self.learning_starts >= self.batch_size else "must be >= batch_size",
            "target_update_every": "" if self.target_update_every >= 1 else "must be >= 1",
            "updates_per_insert": "" if self.updates_per_insert > 0 else "must be > 0",
            "tolerance": "" if self.updates_per_insert <= 0
            or self.tolerance > math.ceil(1 / self.updates_per_insert) + self.n_step
            else "must exceed ceil(1 / updates_per_insert) + n_step, or actors and learner wait on each other",
            "weights_every": "" if self.weights_every >= 1 else "must be >= 1",
            "loss": "" if self.loss in ("huber", "mse") else "must be 'huber' or 'mse'",
            "grad_clip": "" if self.grad_clip > 0 else "must be > 0",
            "udwer_alpha": "" if 0 <= self.udwer_alpha <= 2 else "must be in [0, 2]",
            "udwer_clip": "" if self.udwer_clip >= 1 else "must be >= 1",
            "udwer_human_share": "" if 0 <= self.udwer_human_share < 1 else "must be in [0, 1)",
            "checkpoint_every": "" if self.checkpoint_every >= 1 else "must be >= 1",
        }


@dataclasses.dataclass
class EvalSection:
    every_steps: int = 2_500
    episodes: int = 100
    screen_episodes: int = 10

    def check(self) -> dict[str, str]:
        return {
            "every_steps": "" if self.every_steps >= 1 else "must be >= 1",
            "episodes": "" if self.episodes >= 1 else "must be >= 1",
            "screen_episodes": "" if 0 <= self.screen_episodes <= self.episodes else "must be in 0..episodes",
        }


@dataclasses.dataclass
class TransportSection:
    chunk_size: int = 64
    resend_after_s: float = 5.0
    metrics_every_s: float = 1.0

    def check(self) -> dict[str, str]:
        return {
            "chunk_size": "" if 1 <= self.chunk_size <= 4096 else "must be in 1..4096",
            "resend_after_s": "" if self.resend_after_s > 0 else "must be > 0",
            "metrics_every_s": "" if self.metrics_every_s > 0 else "must be > 0",
        }


@dataclasses.dataclass
class Config:
    run: RunSection = dataclasses.field(default_factory=RunSection)
    network: NetworkSection = dataclasses.field(default_factory=NetworkSection)
    uncertainty: UncertaintySection = dataclasses.field(default_factory=UncertaintySection)
    control: ControlSection = dataclasses.field(default_factory=ControlSection)
    exploration: ExplorationSection = dataclasses.field(default_factory=ExplorationSection)
    expert: ExpertSection = dataclasses.field(default_factory=ExpertSection)
    learner: LearnerSection = dataclasses.field(default_factory=LearnerSection)
    eval: EvalSection = dataclasses.field(default_factory=EvalSection)
    transport: TransportSection = dataclasses.field(default_factory=TransportSection)
    operator: OperatorSection = dataclasses.field(default_factory=OperatorSection)

    @property
    def uses_expert(self) -> bool:
        """Every algorithm but plain DDQN hands control to the expert (eq. 3)."""
        return self.run.algo != "ddqn"

    def actor_seed(self, actor_id: int) -> int:
        """Seed of actor ``actor_id``, derived from the run seed (evaluation actor: id -1)."""
        return (self.run.seed * 1_000_003 + 7919 * (actor_id + 2)) % (2**31 - 1)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _coerce(source: str, field: str, expected: Any, value: Any) -> Any:
    origin = typing.get_origin(expected)
    ok = {
        int: isinstance(value, int) and not isinstance(value, bool),
        float: isinstance(value, (int, float)) and not isinstance(value, bool),
        bool: isinstance(value, bool),
        str: isinstance(value, str),
    }
    if origin is list:
        (item,) = typing.get_args(expected)
        if not isinstance(value, list):
            raise ConfigError(f"{source}: {field}: expected a list, got {value!r}")
        return [_coerce(source, f"{field}[{i}]", item, v) for i, v in enumerate(value)]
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
    setattr(target, key, _coerce(source, f"{section}.{key}", hints[key], value))


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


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
    source = (str(path) if path is not None else "defaults") + (" with --set overrides" if overrides else "")
    for section in dataclasses.fields(Config):
        for key, problem in getattr(cfg, section.name).check().items():
            if problem:
                raise ConfigError(f"{source}: {section.name}.{key} = {getattr(getattr(cfg, section.name), key)!r}: {problem}")
    if cfg.learner.buffer_size < cfg.transport.chunk_size:
        raise ConfigError(f"{source}: learner.buffer_size = {cfg.learner.buffer_size}: must be >= transport.chunk_size")
    return cfg


def save_config(cfg: Config, path: str | Path) -> None:
    Path(path).write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True))
