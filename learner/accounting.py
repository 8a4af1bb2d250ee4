"""Per-actor delivery accounting: which chunk (or episode summary) sequence numbers arrived, gaps,
duplicates."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable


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


class EpisodeLedgers:
    """Which episode summaries of each actor are logged, by the summary's ``seq``: a resent summary
    already logged is a duplicate, and each actor's contiguous count is its ``Credits.acked_episodes``.
    Built from the records already in ``episodes.jsonl``, so a restarted learner knows what it logged."""

    def __init__(self, actors: Iterable[int], logged: Iterable[dict] = ()) -> None:
        self.ledgers = {i: ActorLedger() for i in actors}
        for record in logged:
            self.ledgers[record["actor_id"]].accept(record["seq"], 1)

    def accept(self, actor_id: int, seq: int) -> bool:
        """True if summary ``seq`` of ``actor_id`` is new (log it); False for a duplicate. Raises
        ValueError for an actor not in the run."""
        if actor_id not in self.ledgers:
            raise ValueError(f"episode summary {seq} of unknown actor {actor_id}")
        return self.ledgers[actor_id].accept(seq, 1)

    def acked(self) -> dict[int, int]:
        return {i: ledger.contiguous for i, ledger in self.ledgers.items()}

    @property
    def duplicates(self) -> int:
        return sum(ledger.duplicates for ledger in self.ledgers.values())
