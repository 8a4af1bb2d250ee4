"""One episode's handovers of one kind of step, the expert's or a person's, as the actor counts them."""

from __future__ import annotations

import numpy as np


class Handovers:
    """The runs of consecutive steps of one kind in an episode (each a handover: a person's context
    switch), and for each run after the first its gap: the steps since the run before it ended (how long
    the person called back was away, ``EpisodeSummary.gaps``)."""

    def __init__(self) -> None:
        self.count = 0
        self.gaps: list[int] = []
        self._away = 0
        self._taking = False

    def step(self, taken: bool) -> bool:
        """One env step, ``taken`` by this kind or not; True if a handover begins with it."""
        begins = taken and not self._taking
        if begins:
            if self.count:
                self.gaps.append(self._away)
            self.count += 1
        self._away = 0 if taken else self._away + 1
        self._taking = taken
        return begins

    def gap_array(self) -> np.ndarray:
        return np.array(self.gaps, np.int32)
