"""The typed classes that spell out a transition's columns (for editors and mypy) follow ``TRANSITION_COLUMNS``."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, get_type_hints

import numpy as np
import pytest

from learner.replay import Batch
from protocol.messages import TRANSITION_COLUMNS, Columns, Transition, TransitionChunk, check_columns


def names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def test_a_row_the_columns_a_chunk_and_a_batch_name_the_columns_in_order():
    columns = tuple(TRANSITION_COLUMNS)
    assert Transition._fields == names(Columns) == columns
    assert names(TransitionChunk) == (*columns, "actor_id", "seq")
    assert names(Batch) == (*columns, "expert", "weight", "index", "reference_obs")


def test_every_column_of_a_chunk_and_a_batch_is_typed_as_an_array():
    chunk, batch = get_type_hints(TransitionChunk), get_type_hints(Batch)
    assert all(chunk[name] is np.ndarray and batch[name] is np.ndarray for name in TRANSITION_COLUMNS)


def test_a_class_whose_fields_leave_the_columns_is_refused():
    class Swapped(NamedTuple):
        action: int
        obs: np.ndarray

    with pytest.raises(TypeError, match="Swapped: fields"):
        check_columns(Swapped, Swapped._fields)
    with pytest.raises(TypeError, match="are not TRANSITION_COLUMNS"):
        check_columns(Batch, names(Batch))
