"""The actor's link to a person's operator page over the bus: learns the operator state, shows its steps.

It subscribes to ``operator/state`` (forwarding every state to its listeners, e.g.
:meth:`actors.guidance.Guidance.on_operator_state`) and, while the operator watches this actor,
publishes an :class:`ActorView` per step at most ``fps`` times a second: the observation, plus the
LunarLander scene (terrain, helipad) for the page to draw, or a JPEG of the env's rendering for any
other env (rendered only then).
"""

from __future__ import annotations

import io
import logging
from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np

from protocol.bus import Bus, Inbox
from protocol.codec import encode
from protocol.envs import facts, is_lunar_lander
from protocol.keys import Keys
from protocol.messages import wire_lambda
from protocol.operator import ActorView, OperatorState

log = logging.getLogger(__name__)

JPEG_QUALITY = 70


def drawn_by_page(env_id: str) -> bool:
    """Whether the page draws this env from observation and scene (else it needs rendered frames)."""
    return is_lunar_lander(env_id)


def operator_render_mode(env_id: str, human_expert: bool) -> str | None:
    """The ``render_mode`` to create the actor's env with: "rgb_array" only when a person may watch an
    env the page cannot draw."""
    return "rgb_array" if human_expert and not drawn_by_page(env_id) else None


def lunar_lander_scene(env: gym.Env) -> dict[str, float]:
    """The static drawing of the current LunarLander episode, in world units (see ActorView.scene)."""
    from gymnasium.envs.box2d import lunar_lander as ll

    u = env.unwrapped
    if not isinstance(u, ll.LunarLander):
        raise TypeError(f"a LunarLander scene from {u}")
    scene = {"world_w": ll.VIEWPORT_W / ll.SCALE, "world_h": ll.VIEWPORT_H / ll.SCALE,
             "helipad_x1": float(u.helipad_x1), "helipad_x2": float(u.helipad_x2), "helipad_y": float(u.helipad_y),
             "leg_down": ll.LEG_DOWN / ll.SCALE}
    points = [poly[0] for poly in u.sky_polys] + [u.sky_polys[-1][1]]
    for i, (x, y) in enumerate(points):
        scene[f"ground_x{i}"], scene[f"ground_y{i}"] = float(x), float(y)
    return scene


def jpeg(frame: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, "JPEG", quality=JPEG_QUALITY)
    return buffer.getvalue()


class OperatorLink:
    """One actor's side of the operator page; ``publish`` is called by the actor loop after every step."""

    def __init__(self, bus: Bus, keys: Keys, actor_id: int, env: gym.Env, env_id: str,
                 clock: Callable[[], float], listeners: Sequence[Callable[[OperatorState], None]] = ()) -> None:
        self.bus, self.actor_id, self.env, self.clock = bus, actor_id, env, clock
        self.key = keys.view(actor_id)
        self.listeners = list(listeners)
        self.drawn = drawn_by_page(env_id)
        self.min_gap = 1.0 / facts(env).render_fps
        self.watched = False
        self.scene_episode = -1
        self.last_sent = -np.inf
        self.views_sent = 0
        self.inbox = Inbox(OperatorState, self._on_state)
        self.subscriber = bus.subscribe(keys.operator_state, self.inbox.on)

    def _on_state(self, state: OperatorState) -> None:
        watched = state.present and state.watch == self.actor_id
        if watched and not self.watched:
            self.scene_episode = -1
            self.last_sent = -np.inf
        self.watched = watched
        for listener in self.listeners:
            listener(state)

    def publish(self, episode: int, step: int, obs: np.ndarray, b: float, lam: float, source: str, action: int,
                reward: float, ret: float) -> bool:
        """Send this step's view if watched and due; True if sent. The first view of an episode (and of a
        watch) is always due, so the page gets the scene."""
        if not self.watched:
            return False
        now = self.clock()
        new_scene = self.scene_episode != episode
        if not new_scene and now - self.last_sent < self.min_gap:
            return False
        scene = lunar_lander_scene(self.env) if self.drawn and new_scene else {}
        frame = b"" if self.drawn else jpeg(np.asarray(self.env.render()))
        self.bus.put(self.key, encode(ActorView(
            actor_id=self.actor_id, episode=episode, step=step, obs=np.asarray(obs, np.float32), b=float(b),
            lam=wire_lambda(lam), source=source, action=int(action), reward=float(reward), ret=float(ret),
            n_actions=facts(self.env).n_actions, frame=frame, scene=scene)))
        self.scene_episode, self.last_sent = episode, now
        self.views_sent += 1
        return True

    @property
    def protocol_errors(self) -> int:
        return self.inbox.errors

    def close(self) -> None:
        self.subscriber.close()
