"""``udwer play``: watch a run's greedy agent. Its saved weights fly episodes in the run's env, rendered
by gymnasium (``rgb_array``), into an MP4 or a GIF; each episode's return and outcome is reported.

The episodes are the evaluation actor's (:func:`actors.evaluator.greedy_episode`: argmax of Q with
dropout off, episode i from the reset seed ``seed + i``), so with the evaluator's seed they are the
episodes its evaluation played with the same weights, frame for frame.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import imageio.v2 as imageio
import numpy as np

from actors.evaluator import Episode, greedy_episode
from actors.outcomes import outcome_rule
from actors.policy import NumpyQNetwork
from learner.durable import read_checkpoint
from learner.network import QNetwork
from protocol.config import Config, load_config
from protocol.envs import facts, make_env

log = logging.getLogger(__name__)

WEIGHTS = ("solved", "best", "final")
FORMATS = (".mp4", ".gif")
GIF_STRIDE = 2
"""A GIF keeps every second frame at half the size (imageio's GIF writer holds every frame in memory until
the file is closed, and a GIF compresses frames far less than H.264)."""


def run_config(run_dir: Path) -> Config:
    """The config a run ran with (``config.json``, written by ``udwer run``)."""
    path = run_dir / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{run_dir} holds no config.json: not a run directory of udwer run")
    return load_config(str(path))


def load_policy(run_dir: Path, cfg: Config, weights: str, obs_dim: int, n_actions: int) -> NumpyQNetwork:
    """The greedy agent of ``checkpoints/solved.ckpt`` (the weights whose evaluation solved the task),
    ``checkpoints/best.ckpt`` (those of the best evaluation, which the run delivers with ``eval.deliver =
    "best"``) or ``checkpoints/final.ckpt`` (the learner's last weights), for an env of ``obs_dim`` → ``n_actions``;
    FileNotFoundError saying which is missing, ValueError if the weights do not fit. A solved checkpoint
    without ``layer_norm`` was written before the network could have one."""
    if weights not in WEIGHTS:
        raise ValueError(f"--weights {weights!r}: expected one of {', '.join(WEIGHTS)}")
    path = run_dir / "checkpoints" / f"{weights}.ckpt"
    if not path.exists():
        why, other = {"solved": ("the run never solved the task", "final"),
                      "best": ("the run had no full evaluation, or eval.deliver = 'final'", "final")}.get(
            weights, ("the run has not finished", "solved"))
        raise FileNotFoundError(f"{path} does not exist ({why}); --weights {other} plays the other weights")
    state = read_checkpoint(path, unversioned=True)
    if weights in ("solved", "best"):
        policy = NumpyQNetwork(state["params"], state["dropout"], bool(state.get("layer_norm", False)))
    else:
        net = QNetwork(obs_dim, n_actions, cfg.network.hidden, cfg.network.dropout, cfg.network.layer_norm)
        try:
            net.load_state_dict(state["online"])
        except RuntimeError as exc:
            raise ValueError(f"{path}: the weights do not fit {cfg.run.env_id} with network.hidden "
                             f"{cfg.network.hidden}, network.layer_norm {cfg.network.layer_norm}: {exc}") from exc
        policy = NumpyQNetwork(net.export(), cfg.network.dropout, cfg.network.layer_norm)
    if (policy.obs_dim, policy.n_actions) != (obs_dim, n_actions):
        raise ValueError(f"{path}: weights for {policy.obs_dim}→{policy.n_actions} do not fit {cfg.run.env_id}")
    return policy


class Clip:
    """Frames into an MP4 (every frame, at the env's frame rate) or a GIF (see :data:`GIF_STRIDE`)."""

    def __init__(self, path: Path, fps: float) -> None:
        if path.suffix.lower() not in FORMATS:
            raise ValueError(f"--out {path}: expected a file ending in {' or '.join(FORMATS)}")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.frames = path, 0
        self.gif = path.suffix.lower() == ".gif"
        if self.gif:
            self.writer = imageio.get_writer(path, duration=1000.0 * GIF_STRIDE / fps, loop=0)
        else:
            self.writer = imageio.get_writer(path, fps=fps, macro_block_size=2)   # H.264 in yuv420p: even sizes

    def add(self, frame: np.ndarray) -> None:
        if self.gif:
            if self.frames % GIF_STRIDE == 0:
                self.writer.append_data(frame[::2, ::2])
        else:
            self.writer.append_data(frame)
        self.frames += 1

    def close(self) -> None:
        self.writer.close()


@dataclasses.dataclass
class Played:
    """What :func:`play` played: the episodes, in order, their seeds, the clip and the first episode's stills."""

    episodes: list[Episode]
    seeds: list[int]
    out: Path
    frames: int
    stills: list[tuple[int, np.ndarray]]


def play(run_dir: Path, weights: str = "solved", episodes: int = 3, out: Path | None = None,
         seed: int | None = None, stills: int = 0) -> Played:
    """Play ``episodes`` greedy episodes with the run's ``weights`` and write them into ``out`` (default
    ``<run_dir>/play-<weights>.mp4``); ``seed``: the first episode's reset seed (default: the
    evaluation actor's, ``Config.actor_seed(-1)``). ``stills``: that many frames of the first episode,
    evenly spaced from its start to its end, each with its step (the episode is played once unrendered
    first, to know its length)."""
    if episodes < 1:
        raise ValueError(f"--episodes {episodes}: expected at least 1")
    cfg = run_config(run_dir)
    seed = cfg.actor_seed(-1) if seed is None else seed
    out = out if out is not None else run_dir / f"play-{weights}.mp4"
    env = make_env(cfg.run.env_id, render_mode="rgb_array")
    played: list[Episode] = []
    kept: list[tuple[int, np.ndarray]] = []
    try:
        env_facts = facts(env)
        policy = load_policy(run_dir, cfg, weights, env_facts.obs_dim, env_facts.n_actions)
        rule = outcome_rule(cfg.run.env_id)
        at: set[int] = set()
        if stills:
            length = greedy_episode(env, policy, seed, rule).length
            at = {round(k * length / max(stills - 1, 1)) for k in range(stills)}
        clip = Clip(out, env_facts.render_fps)

        def frame(t: int) -> None:
            image = np.asarray(env.render())
            clip.add(image)
            if not played and t in at:
                kept.append((t, image))

        try:
            for i in range(episodes):
                episode = greedy_episode(env, policy, seed + i, rule, frame)
                log.info("episode %d (seed %d): return %.2f, %s, %d steps", i + 1, seed + i, *episode)
                played.append(episode)
        finally:
            clip.close()
    finally:
        env.close()
    return Played(played, [seed + i for i in range(episodes)], out, clip.frames, kept)
