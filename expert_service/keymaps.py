"""Held keys → discrete action, with gymnasium's play semantics: the set of keys held decides.

The page sends raw ``KeyboardEvent.key`` names; arrows and WASD both name directions. A set that is
not in an env's map (no key, or an unmapped combination) is that env's no-op action.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

from protocol.envs import family, is_lunar_lander

DIRECTIONS = {"arrowup": "up", "w": "up", "arrowdown": "down", "s": "down",
              "arrowleft": "left", "a": "left", "arrowright": "right", "d": "right"}


def canonical(key: str) -> str:
    """A key name as the maps spell it: a direction, a digit, or the lower-cased name."""
    name = key.lower()
    return DIRECTIONS.get(name, " " if name in ("space", "spacebar") else name)


@dataclasses.dataclass(frozen=True)
class KeyMap:
    """``actions`` maps a frozenset of canonical key names to an action; ``labels`` name the actions."""

    actions: dict[frozenset[str], int]
    noop: int
    labels: dict[int, str]

    @property
    def keys(self) -> frozenset[str]:
        return frozenset().union(*self.actions)

    def action(self, held: Iterable[str]) -> int:
        return self.actions.get(frozenset(canonical(k) for k in held) & self.keys, self.noop)

    def takes(self, key: str) -> bool:
        """Whether pressing ``key`` can change the action (it is one of this map's keys)."""
        return canonical(key) in self.keys

    def describe(self) -> list[dict]:
        """The map as the page shows it: one row per key set."""
        rows = [{"keys": _row_name(keys), "action": a, "label": self.labels.get(a, str(a))}
                for keys, a in self.actions.items()]
        return [{"keys": NO_KEY_ROW, "action": self.noop, "label": self.labels.get(self.noop, str(self.noop))}, *rows]

    def row(self, held: Iterable[str]) -> str:
        """The row of :meth:`describe` that the held keys select (no key, or a set not in the map: the first)."""
        keys = frozenset(canonical(k) for k in held) & self.keys
        return _row_name(keys) if keys in self.actions else NO_KEY_ROW


NO_KEY_ROW = "(none)"


def _row_name(keys: frozenset[str]) -> str:
    return "+".join(sorted(keys))


def _map(actions: dict[tuple[str, ...], int], noop: int, labels: dict[int, str]) -> KeyMap:
    return KeyMap({frozenset(k): a for k, a in actions.items()}, noop, labels)


def keymap_for(env_id: str, n_actions: int) -> KeyMap:
    """The key map of ``env_id``: LunarLander, CartPole, Acrobot and MountainCar are known; any other
    env maps the digits 0-9 to its first ten actions."""
    if is_lunar_lander(env_id):
        return _map({("down",): 0, ("up",): 2, ("left",): 1, ("right",): 3, ("up", "left"): 1, ("up", "right"): 3}, 0,
                    {0: "engines off", 1: "left engine: push left", 2: "main engine", 3: "right engine: push right"})
    if family(env_id) == "CartPole":
        return _map({("left",): 0, ("right",): 1}, 0, {0: "push left", 1: "push right"})
    if family(env_id) in ("Acrobot", "MountainCar"):
        return _map({("left",): 0, ("right",): 2}, 1, {0: "left", 1: "none", 2: "right"})
    return _map({(str(a),): a for a in range(min(n_actions, 10))}, 0, {})
