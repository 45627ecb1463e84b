"""What the simulated devices record (commands heard, expressions shown, words said), kept
for tests and for ``affecta faults``, bounded: a simulation of days would otherwise keep
every one of them, and the garbage collector's full passes grew with them (tens of ms a
pass after a simulated day), longer than a tick when the simulation is paced to be watched.
"""

from __future__ import annotations

from typing import TypeVar

T = TypeVar("T")


class Recent(list[T]):
    """A list that keeps its newest ``limit`` items, oldest first. When full, the oldest
    tenth is dropped at once, so appends stay cheap; :attr:`dropped` counts them."""

    def __init__(self, limit: int) -> None:
        super().__init__()
        if limit < 10:
            raise ValueError(f"limit must be >= 10, got {limit}")
        self.limit = limit
        #: How many items were dropped from the front so far.
        self.dropped = 0

    def append(self, item: T) -> None:
        if len(self) >= self.limit:
            cut = self.limit // 10
            del self[:cut]
            self.dropped += cut
        super().append(item)


__all__ = ["Recent"]
