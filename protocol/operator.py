"""Messages between actors and a person's operator page (through the human expert backend).

- actor → operator, on ``actor/<id>/view``: :class:`ActorView`, only while the operator watches that
  actor or a person flies it, at most at the env's render rate.
- operator → actors, on ``operator/state``: :class:`OperatorState`, re-published every ~0.5 s and on
  every change, so an actor that starts late learns it within half a second.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from protocol.codec import Array, Bool, Bytes, Float, FloatMap, Int, Message, ProtocolError, Str, message
from protocol.messages import SOURCES

MAX_FRAME_BYTES = 1 << 20


@message
@dataclasses.dataclass
class ActorView(Message):
    """What one actor shows the operator: its state at ``step`` of ``episode``.

    ``source`` says who chose the last step's ``action`` (one of :data:`protocol.messages.SOURCES`; ``action``
    is -1 before an episode's first step), ``reward`` is that step's reward and ``ret`` the episode's return
    so far. ``frame`` is a JPEG of the env's ``rgb_array`` rendering for envs the page cannot draw (empty
    otherwise). ``scene`` is env-specific static drawing data, sent on an episode's first view and whenever
    watching starts (empty otherwise); LunarLander's names the world size, the helipad and the terrain
    polyline (``world_w``, ``world_h``, ``helipad_x1``, ``helipad_x2``, ``helipad_y``, ``ground_x<i>``,
    ``ground_y<i>``).
    """

    TYPE = "actor_view"
    SCHEMA = {
        "actor_id": Int(0, 1 << 20),
        "episode": Int(0),
        "step": Int(0),
        "obs": Array("float32", 1),
        "b": Float(),
        "lam": Float(),
        "source": Str(16, SOURCES),
        "action": Int(-1, 1 << 16),
        "reward": Float(),
        "ret": Float(),
        "n_actions": Int(1, 1 << 16),
        "frame": Bytes(MAX_FRAME_BYTES),
        "scene": FloatMap(256),
    }
    actor_id: int
    episode: int
    step: int
    obs: np.ndarray
    b: float
    lam: float
    source: str
    action: int
    reward: float
    ret: float
    n_actions: int
    frame: bytes = b""
    scene: dict = dataclasses.field(default_factory=dict)

    def validate(self) -> None:
        if self.obs.shape[0] > 4096:
            raise ProtocolError(f"actor_view: observation of {self.obs.shape[0]} values")
        if self.frame and not self.frame.startswith(b"\xff\xd8"):
            raise ProtocolError("actor_view: frame is not a JPEG")


@message
@dataclasses.dataclass
class OperatorState(Message):
    """The operator's attention: ``watch`` is the actor whose view the page shows, ``claim`` the actor a
    person took control of at will (Space), -1 for none; ``present``: a page is connected and its
    heartbeat is fresh."""

    TYPE = "operator_state"
    SCHEMA = {
        "operator_id": Str(64),
        "watch": Int(-1, 1 << 20),
        "claim": Int(-1, 1 << 20),
        "present": Bool(),
    }
    operator_id: str
    watch: int
    claim: int
    present: bool
