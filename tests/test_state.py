"""learner.state: snapshots of the learner's plain objects round-trip, and a snapshot of another shape is refused."""

from __future__ import annotations

import numpy as np
import pytest

from learner.state import load_object_state, object_state
from learner.weighting import Eq5Weighting, UdwerWeighting


def test_a_snapshot_round_trips_and_is_a_copy():
    w = UdwerWeighting(0.5, 2.0, 0.3)
    w.insert(np.array([0.5, 2.0, 1.0], np.float32), np.array([False, False, True]))
    state = object_state(w)
    fresh = UdwerWeighting(0.5, 2.0, 0.3)
    load_object_state(fresh, state)
    assert vars(fresh) == vars(w)
    w.insert(np.array([3.0], np.float32), np.array([False]))
    assert fresh.n_m == 2 and fresh.machine_sum == pytest.approx(np.log(0.5) + np.log(2.0))


def test_a_snapshot_with_an_attribute_the_object_lacks_is_refused():
    state = object_state(Eq5Weighting())
    state["inv_sum"] = 3.0
    with pytest.raises(ValueError, match="Eq5Weighting has no inv_sum"):
        load_object_state(Eq5Weighting(), state)
