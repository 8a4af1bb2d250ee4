"""Key expressions of one run; everything lives under ``udwer/<run_id>/``."""

from __future__ import annotations

import re

_RUN_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_run_id(run_id: str) -> str:
    """Return ``run_id`` if it is a single safe key chunk, else raise ValueError."""
    if not _RUN_ID.match(run_id):
        raise ValueError(f"run id {run_id!r} must be 1-64 characters of [A-Za-z0-9_.-]")
    return run_id


class Keys:
    """The key space of run ``run_id``; docs/DESIGN.md §1 says who publishes and who reads each key."""

    def __init__(self, run_id: str) -> None:
        self.root = f"udwer/{check_run_id(run_id)}"

    def transitions(self, actor_id: int | str) -> str:
        return f"{self.root}/actor/{actor_id}/transitions"

    def episodes(self, actor_id: int | str) -> str:
        return f"{self.root}/actor/{actor_id}/episodes"

    def actor_status(self, actor_id: int | str) -> str:
        return f"{self.root}/actor/{actor_id}/status"

    def credits(self, actor_id: int | str) -> str:
        return f"{self.root}/actor/{actor_id}/credits"

    def view(self, actor_id: int | str) -> str:
        return f"{self.root}/actor/{actor_id}/view"

    @property
    def views_all(self) -> str:
        return f"{self.root}/actor/*/view"

    @property
    def episodes_all(self) -> str:
        return f"{self.root}/actor/*/episodes"

    @property
    def operator_state(self) -> str:
        return f"{self.root}/operator/state"

    @property
    def weights(self) -> str:
        return f"{self.root}/weights"

    @property
    def weights_latest(self) -> str:
        return f"{self.root}/weights/latest"

    @property
    def expert_act(self) -> str:
        return f"{self.root}/expert/act"

    @property
    def eval_results(self) -> str:
        return f"{self.root}/eval/results"

    @property
    def eval_acks(self) -> str:
        return f"{self.root}/eval/acks"

    @property
    def control(self) -> str:
        return f"{self.root}/control"

    def alive(self, role: str, ident: int | str) -> str:
        return f"{self.root}/alive/{role}/{ident}"

    def alive_all(self, role: str = "*") -> str:
        return f"{self.root}/alive/{role}/*"

    def metrics(self, role: str, ident: int | str) -> str:
        return f"{self.root}/metrics/{role}/{ident}"

    @property
    def metrics_all(self) -> str:
        return f"{self.root}/metrics/**"
