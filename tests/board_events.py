"""A run's TensorBoard events read back with TensorBoard's own reader (``EventAccumulator``)."""

from __future__ import annotations

from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.util import tensor_util


def read_board(root: Path) -> dict[str, dict[str, list[tuple[int, float]]]]:
    """Part (``.``: ``root`` itself, the learner's and the evaluator's; ``actor-0``, ...) → tag → its (step,
    value) points, in the order written."""
    parts = {}
    for part in [root, *sorted(p for p in root.iterdir() if p.is_dir())]:
        events = EventAccumulator(str(part), size_guidance={"tensors": 0})
        events.Reload()
        parts[part.relative_to(root).as_posix()] = {
            tag: [(e.step, float(tensor_util.make_ndarray(e.tensor_proto))) for e in events.Tensors(tag)]
            for tag in events.Tags()["tensors"]}
    return parts


def values(points: list[tuple[int, float]]) -> list[float]:
    return [v for _, v in points]
