"""Every message that crosses a process boundary, with its schema.

Who sends what (keys in :mod:`protocol.keys`):

- actor → learner: :class:`TransitionChunk`, :class:`EpisodeSummary`, :class:`ActorStatus`
- learner → actors: :class:`PolicyWeights` (put and ``weights/latest`` queryable), :class:`Credits`,
  :class:`Control`
- actor → expert (query) → actor: :class:`InterventionRequest` / :class:`InterventionReply`
- actor ↔ a person's operator page: :class:`protocol.operator.ActorView` / :class:`protocol.operator.OperatorState`
- evaluation actor → learner (query on ``eval/results``) → evaluation actor: :class:`EvalResult` /
  :class:`EvalAck`
- any role → anyone: :class:`Metrics`
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from protocol.codec import Array, ArrayList, Bool, Float, FloatMap, Int, Message, ProtocolError, Str, message
from protocol.envs import OUTCOMES

SOURCES = ("agent", "human", "heuristic", "noisy")
"""Who acted in a step; a transition's ``source`` is the index. "human" is a person only; "heuristic" and
"noisy" are programs (also a human backend's fallback). "expert" is anyone but the agent."""
LAMBDA_NEVER = 1e30
"""λ on the wire when it is infinite (no takeover at any b): the codec carries finite floats only."""


def wire_lambda(lam: float) -> float:
    """λ as an :class:`InterventionRequest` carries it: infinite becomes :data:`LAMBDA_NEVER`."""
    return min(float(lam), LAMBDA_NEVER)


MAX_CHUNK = 4096

TRANSITION_COLUMNS: dict[str, Array] = {
    "obs": Array("float32", 2),
    "action": Array("int64", 1),
    "reward": Array("float32", 1),
    "next_obs": Array("float32", 2),
    "terminated": Array("bool", 1),
    "truncated": Array("bool", 1),
    "discount": Array("float32", 1),
    "b": Array("float32", 1),
    "source": Array("int8", 1),
    "agent_action": Array("int64", 1),
    "policy_version": Array("int64", 1),
    "episode": Array("int64", 1),
}
"""The one definition of a transition: the chunk's columns, the actor's rows, the replay's columns and a
sampled batch all follow it (eq. 4's tuple plus bookkeeping).

Row i is (obs, action, reward, next_obs, terminated, truncated, discount, b, source, agent_action)
acted under weights ``policy_version`` in episode ``episode``. With n-step returns, ``reward`` is
R^(k) = Σ_{j<k} γ^j r_{t+j}, ``next_obs`` is s_{t+k} and ``discount`` is γ^k (k = 1: the plain eq. 4
tuple). ``b``, ``source`` (index into :data:`SOURCES`) and ``agent_action`` (what the agent proposed
either way) belong to step t. Rank-2 columns hold one observation vector per row.
"""


def check_columns(cls: type, fields: tuple[str, ...]) -> None:
    """Raise TypeError unless ``fields`` are :data:`TRANSITION_COLUMNS` in order: the typed classes that spell
    the columns out (so an editor and the type checker see them) follow the one definition."""
    if fields != tuple(TRANSITION_COLUMNS):
        raise TypeError(f"{cls.__name__}: fields {fields} are not TRANSITION_COLUMNS {tuple(TRANSITION_COLUMNS)}")


class Transition(NamedTuple):
    """One row of a TransitionChunk, with the fields of :data:`TRANSITION_COLUMNS`."""

    obs: np.ndarray
    action: int
    reward: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool
    discount: float
    b: float
    source: int
    agent_action: int
    policy_version: int
    episode: int


check_columns(Transition, Transition._fields)


@dataclasses.dataclass
class Columns:
    """Rows of transitions, one array per column of :data:`TRANSITION_COLUMNS`: what a chunk carries and a
    sampled batch holds."""

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    discount: np.ndarray
    b: np.ndarray
    source: np.ndarray
    agent_action: np.ndarray
    policy_version: np.ndarray
    episode: np.ndarray


check_columns(Columns, tuple(f.name for f in dataclasses.fields(Columns)))


@message
@dataclasses.dataclass
class TransitionChunk(Columns, Message):
    """Consecutive transitions of one actor, numbered by ``seq`` from 0 (columns: :data:`TRANSITION_COLUMNS`)."""

    TYPE = "transitions"
    SCHEMA = {"actor_id": Int(0, 1 << 20), "seq": Int(0), **TRANSITION_COLUMNS}
    actor_id: int
    seq: int

    def __len__(self) -> int:
        return int(self.action.shape[0])

    def validate(self) -> None:
        n = len(self)
        if not 0 < n <= MAX_CHUNK:
            raise ProtocolError(f"transitions: chunk of {n} rows, expected 1..{MAX_CHUNK}")
        for name in TRANSITION_COLUMNS:
            rows = getattr(self, name).shape[0]
            if rows != n:
                raise ProtocolError(f"transitions: field {name!r} has {rows} rows, expected {n}")
        if self.next_obs.shape != self.obs.shape:
            raise ProtocolError(f"transitions: obs {self.obs.shape} / next_obs {self.next_obs.shape} do not match")
        if ((self.discount < 0) | (self.discount > 1)).any():
            raise ProtocolError("transitions: discount outside [0, 1]")
        if (self.b < 0).any():
            raise ProtocolError("transitions: negative uncertainty b")
        if (self.action < 0).any() or (self.agent_action < 0).any():
            raise ProtocolError("transitions: negative action index")
        if ((self.source < 0) | (self.source >= len(SOURCES))).any():
            raise ProtocolError(f"transitions: source outside 0..{len(SOURCES) - 1}")


def chunk_of(actor_id: int, seq: int, rows: list[Transition], obs_dim: int) -> TransitionChunk:
    """The chunk holding ``rows``, each column in its schema dtype."""
    columns = dict(zip(TRANSITION_COLUMNS, zip(*rows)))
    arrays = {}
    for name, spec in TRANSITION_COLUMNS.items():
        array = np.asarray(columns[name], spec.dtype)
        arrays[name] = array.reshape(-1, obs_dim) if spec.ndim == 2 else array
    return TransitionChunk(actor_id=actor_id, seq=seq, **arrays)


@message
@dataclasses.dataclass
class EpisodeSummary(Message):
    """One finished training episode of an actor, resent until acknowledged (``Credits.acked_episodes``).

    ``seq`` numbers the actor's summaries without gaps (its episodes minus those aborted before this one),
    so the learner can acknowledge them by one count and drop a resent one as a duplicate.
    ``handovers``: the episode's separate runs of consecutive expert steps (a person's context switches).
    ``watched``: the episode's steps an expert was shown, asked about by the actor (every step of a watching
    method while the actor's share of the expert budget lasts; else the steps the agent handed over, a
    demonstration's, or those a person held): what a human-gated method costs a person. Every expert step
    is one of them, so ``expert_steps <= watched <= length``. ``gaps``: for each handover after the
    episode's first, the agent's steps since the one before it ended (at least 1; ``handovers - 1`` of
    them): how long a person called back was away, which sets what a robot-gated method's handovers cost
    (``protocol.cost``). ``person_gaps``: for each run of steps a person chose at the page after the
    episode's first, the steps since the one before it ended that were not the person's (the agent's and a
    fallback program's alike): what the page shows the person they paid."""

    TYPE = "episode"
    SINCE = 7
    SCHEMA = {
        "actor_id": Int(0),
        "seq": Int(0),
        "episode": Int(0),
        "ret": Float(),
        "length": Int(1),
        "expert_steps": Int(0),
        "handovers": Int(0),
        "watched": Int(0),
        "gaps": Array("int32", 1),
        "person_gaps": Array("int32", 1),
        "outcome": Str(16, OUTCOMES),
        "env_steps": Int(0),
        "policy_version": Int(0),
    }
    actor_id: int
    seq: int
    episode: int
    ret: float
    length: int
    expert_steps: int
    handovers: int
    watched: int
    gaps: np.ndarray
    person_gaps: np.ndarray
    outcome: str
    env_steps: int
    policy_version: int

    def validate(self) -> None:
        if self.expert_steps > self.length:
            raise ProtocolError("episode: expert_steps exceeds length")
        if not self.expert_steps <= self.watched <= self.length:
            raise ProtocolError("episode: watched must be at least expert_steps (the expert was asked at each of "
                                "its steps) and at most length")
        if self.handovers > self.expert_steps or (self.handovers == 0) != (self.expert_steps == 0):
            raise ProtocolError("episode: handovers must be at least 1 and at most expert_steps when the expert "
                                "acted, 0 otherwise")
        if len(self.gaps) != max(self.handovers - 1, 0):
            raise ProtocolError(f"episode: {len(self.gaps)} gaps for {self.handovers} handovers (one per handover after "
                                "the first)")
        if len(self.gaps) and (int(self.gaps.min()) < 1 or int(self.gaps.sum()) > self.length - self.expert_steps):
            raise ProtocolError("episode: every gap between handovers is at least 1 agent step, and together they "
                                "are at most the agent's steps (length - expert_steps)")
        if len(self.person_gaps) and (int(self.person_gaps.min()) < 1
                                      or int(self.person_gaps.sum()) + len(self.person_gaps) >= self.length):
            raise ProtocolError("episode: every gap between a person's handovers is at least 1 step, and with a step "
                                "of each handover they are fewer than the episode's steps")


@message
@dataclasses.dataclass
class ActorStatus(Message):
    """An actor's running totals over all its incarnations, put every ``transport.metrics_every_s``.
    ``done`` marks its last one, sent after every chunk and summary is acknowledged and then resent every
    ``transport.resend_after_s`` until ``Credits.final_status`` says the learner logged it: the learner's
    count of what the actor sent (``transitions_sent``) is the one in its final status. ``aborted``
    counts episodes cut short by a crash of the actor (they have no outcome and no summary).
    ``handovers``: separate runs of consecutive expert steps within an episode; ``watched``: the steps an
    expert was shown (:class:`EpisodeSummary`), at least ``expert_steps`` and at most ``env_steps``."""

    TYPE = "actor_status"
    SCHEMA = {
        "actor_id": Int(0),
        "env_steps": Int(0),
        "episodes": Int(0),
        "chunks_sent": Int(0),
        "transitions_sent": Int(0),
        "resent_chunks": Int(0),
        "expert_steps": Int(0),
        "handovers": Int(0),
        "watched": Int(0),
        "expert_timeouts": Int(0),
        "weight_versions": Int(0),
        "aborted": Int(0),
        "done": Bool(),
    }
    actor_id: int
    env_steps: int
    episodes: int
    chunks_sent: int
    transitions_sent: int
    resent_chunks: int
    expert_steps: int
    handovers: int
    watched: int
    expert_timeouts: int
    weight_versions: int
    aborted: int
    done: bool

    def validate(self) -> None:
        if not self.expert_steps <= self.watched <= self.env_steps:
            raise ProtocolError("actor_status: watched must be at least expert_steps and at most env_steps")


LAYER_NORM_EPS = 1e-5
"""The ε of the hidden layers' LayerNorm (torch's default), in the learner's network and the actors' alike."""


class Layer(NamedTuple):
    """One layer of the Q-network as the weights carry it: z = x @ w + b (w shaped (in, out)); a hidden
    layer of a network with LayerNorm then normalises z over its units, gain·(z − mean)/sqrt(var + ε) + shift
    (``gain`` and ``shift`` None without LayerNorm and for the head)."""

    w: np.ndarray
    b: np.ndarray
    gain: np.ndarray | None
    shift: np.ndarray | None


def network_layers(params: list[np.ndarray], layer_norm: bool) -> list[Layer]:
    """The layers of ``params``: ``[W, b]`` per layer, or with ``layer_norm`` ``[W, b, gain, shift]`` per
    hidden layer and ``[W, b]`` for the head. ProtocolError naming the layer and the shapes for anything else."""
    per_hidden, kind = (4, "[W, b, gain, shift]") if layer_norm else (2, "[W, b]")
    hint = (" (weights without LayerNorm, sent as layer_norm = true?)" if layer_norm
            else " (weights with LayerNorm's gain and shift, sent as layer_norm = false?)")
    if len(params) < 2 or (len(params) - 2) % per_hidden:
        raise ProtocolError(f"weights: {len(params)} arrays are not hidden layers of {kind} and a head [W, b]{hint}")
    layers: list[Layer] = []
    at = 0
    while at < len(params):
        take = 2 if at == len(params) - 2 else per_hidden
        w, b, *norm = params[at: at + take]
        i, at = len(layers), at + take
        if w.ndim != 2 or b.shape != (w.shape[1],):
            raise ProtocolError(f"weights: layer {i} has W {w.shape} and b {b.shape}{hint if w.ndim != 2 else ''}")
        if layers and w.shape[0] != layers[-1].w.shape[1]:
            raise ProtocolError(f"weights: layer {i} input {w.shape[0]} != previous width {layers[-1].w.shape[1]}")
        if any(p.shape != b.shape for p in norm):
            raise ProtocolError(f"weights: layer {i}'s LayerNorm gain {norm[0].shape} and shift {norm[1].shape} do not "
                                f"match its width {w.shape[1]}{hint}")
        layers.append(Layer(w, b, *(norm or (None, None))))
    return layers


@message
@dataclasses.dataclass
class PolicyWeights(Message):
    """Q-network parameters as :func:`network_layers` reads them: ``[W1, b1, W2, b2, ...]`` (W as in
    x @ W), ReLU between layers; with ``layer_norm`` each hidden layer's ``[W, b, gain, shift]``, its
    LayerNorm between the affine map and the ReLU.

    ``dropout`` is the rate of the dropout after each hidden layer (MC-dropout, eq. 1). ``final``
    marks the weights at the end of training.
    """

    TYPE = "weights"
    SCHEMA = {
        "version": Int(0),
        "env_steps": Int(0),
        "updates": Int(0),
        "dropout": Float(),
        "params": ArrayList("float32"),
        "final": Bool(),
        "layer_norm": Bool(),
    }
    version: int
    env_steps: int
    updates: int
    dropout: float
    params: list
    final: bool
    layer_norm: bool = False

    def validate(self) -> None:
        if not 0.0 <= self.dropout < 1.0:
            raise ProtocolError(f"weights: dropout {self.dropout} outside [0, 1)")
        network_layers(self.params, self.layer_norm)


@message
@dataclasses.dataclass
class InterventionRequest(Message):
    """A query to the expert about state ``obs``.

    ``kind="takeover"``: b ≥ λ (eq. 3), the agent hands control over and the expert must act.
    ``kind="watch"``: the expert watches every step and itself decides whether to take over (the PHIL
    baseline); its reply's ``intervene`` says whether it did. ``lam`` is the λ in force
    (:func:`wire_lambda`). ``held``: the actor asks because the expert kept control at its previous step
    (the reply said ``hold``) or because the operator claimed this actor, not because b ≥ λ.
    """

    TYPE = "intervention_request"
    SCHEMA = {
        "kind": Str(16, ("takeover", "watch")),
        "actor_id": Int(0),
        "episode": Int(0),
        "step": Int(0),
        "obs": Array("float32", 1),
        "agent_action": Int(0),
        "b": Float(),
        "lam": Float(),
        "held": Bool(),
        "n_actions": Int(1, 1 << 16),
    }
    actor_id: int
    episode: int
    step: int
    obs: np.ndarray
    agent_action: int
    b: float
    lam: float
    held: bool
    n_actions: int
    kind: str = "takeover"

    def validate(self) -> None:
        if self.agent_action >= self.n_actions:
            raise ProtocolError(f"intervention_request: agent_action {self.agent_action} of {self.n_actions} actions")


@message
@dataclasses.dataclass
class InterventionReply(Message):
    """The expert's answer to one request.

    ``intervene`` is False when no expert acts this step (a watch let pass, a person's control ended,
    or a human backend whose fallback is the agent); then the actor's agent acts. ``source`` names who
    produced ``action`` (one of :data:`SOURCES`: a human backend's fallback says "heuristic" or
    "noisy", and "agent" when the agent's own action stands, which never intervenes). ``hold``: the
    expert keeps control, so the actor asks again at its next step with
    ``held=True`` even if b < λ. ``pace_hz`` (0: none): while held, the actor steps no faster than this.
    ``wait``: the request is queued for a person; the actor must not step and asks again after ~20 ms
    (the backend ends the wait with a fallback answer after its offer timeout).
    """

    TYPE = "intervention_reply"
    SCHEMA = {
        "action": Int(0),
        "intervene": Bool(),
        "expert_id": Str(64),
        "source": Str(16, SOURCES),
        "hold": Bool(),
        "pace_hz": Float(),
        "wait": Bool(),
    }
    action: int
    intervene: bool
    expert_id: str
    source: str
    hold: bool = False
    pace_hz: float = 0.0
    wait: bool = False

    def validate(self) -> None:
        if self.pace_hz < 0:
            raise ProtocolError(f"intervention_reply: pace_hz {self.pace_hz} < 0")
        if self.source == "agent" and self.intervene:
            raise ProtocolError("intervention_reply: the agent's own action cannot intervene")


@message
@dataclasses.dataclass
class Credits(Message):
    """Learner → one actor: rate-limiter allowance and acknowledgement.

    The actor may have taken at most ``allowed_steps`` env steps in total; every chunk with
    ``seq < acked_seq`` has been stored and need not be resent, and every episode summary with
    ``seq < acked_episodes`` has been logged. ``final_status``: the actor's last :class:`ActorStatus`
    (``done``) is in the learner's log and durable, so the actor may stop resending it and exit. All only
    grow, so a lost Credits message is repaired by the next one (or by the reply to the next resend).
    """

    TYPE = "credits"
    SCHEMA = {"actor_id": Int(0), "allowed_steps": Int(0), "acked_seq": Int(0), "acked_episodes": Int(0),
              "final_status": Bool()}
    actor_id: int
    allowed_steps: int
    acked_seq: int
    acked_episodes: int
    final_status: bool


@message
@dataclasses.dataclass
class Control(Message):
    """Run control for every role.

    ``stop``: training actors finish (task solved, episode budget); the evaluator and expert stay for
    the final evaluation. ``shutdown``: every role exits now (sent by the learner once it is done, or
    by the launcher on interruption).
    """

    TYPE = "control"
    SCHEMA = {"command": Str(16, ("stop", "shutdown")), "reason": Str(256)}
    command: str
    reason: str


@message
@dataclasses.dataclass
class EvalResult(Message):
    """Greedy evaluation of one weight version by the agent alone (no expert, nothing stored)."""

    TYPE = "eval"
    SCHEMA = {
        "weight_version": Int(0),
        "env_steps": Int(0),
        "returns": Array("float32", 1),
        "outcomes": FloatMap(8),
        "final": Bool(),
    }
    weight_version: int
    env_steps: int
    returns: np.ndarray
    outcomes: dict
    final: bool

    def validate(self) -> None:
        if self.returns.shape[0] == 0:
            raise ProtocolError("eval: no episodes")
        if set(self.outcomes) - set(OUTCOMES):
            raise ProtocolError(f"eval: unknown outcomes {sorted(set(self.outcomes) - set(OUTCOMES))}")

    @property
    def identity(self) -> tuple[int, int, bool]:
        """What tells evaluations apart: the weights, how many episodes (a screen or a full evaluation of
        the same weights) and whether they were the final ones. A learner never reuses a weight version."""
        return self.weight_version, int(self.returns.shape[0]), self.final


@message
@dataclasses.dataclass
class EvalAck(Message):
    """The learner's reply to an :class:`EvalResult` query: the evaluation with this identity is in
    ``evals.jsonl`` and durable (``duplicate``: it was there already, from an earlier delivery).
    ``kept``: the learner keeps the weights it played, as a candidate for the policy the run delivers
    (``eval.deliver = "best"``); False for any other evaluation, and for a candidate whose weights the
    learner no longer held (one restarted since they were published), which cannot be delivered."""

    TYPE = "eval_ack"
    SCHEMA = {"weight_version": Int(0), "episodes": Int(1), "final": Bool(), "duplicate": Bool(), "kept": Bool()}
    SINCE = 6
    weight_version: int
    episodes: int
    final: bool
    duplicate: bool
    kept: bool

    @property
    def identity(self) -> tuple[int, int, bool]:
        return self.weight_version, self.episodes, self.final


@message
@dataclasses.dataclass
class Metrics(Message):
    """Periodic scalar metrics of one process."""

    TYPE = "metrics"
    SCHEMA = {"role": Str(32), "id": Str(64), "values": FloatMap()}
    role: str
    id: str
    values: dict
