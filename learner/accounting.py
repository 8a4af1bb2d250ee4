"""Per-actor delivery accounting: which chunk sequence numbers arrived, gaps, duplicates."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass
class ActorLedger:
    received: set[int] = dataclasses.field(default_factory=set)
    contiguous: int = 0
    duplicates: int = 0
    stored: int = 0

    def accept(self, seq: int, rows: int) -> bool:
        """True if chunk ``seq`` is new (store it); False for a duplicate (counted, dropped)."""
        if seq < self.contiguous or seq in self.received:
            self.duplicates += 1
            return False
        self.received.add(seq)
        while self.contiguous in self.received:
            self.received.discard(self.contiguous)
            self.contiguous += 1
        self.stored += rows
        return True

    @property
    def gaps(self) -> int:
        """Chunks missing below the highest one received."""
        if not self.received:
            return 0
        return max(self.received) + 1 - self.contiguous - len(self.received)
