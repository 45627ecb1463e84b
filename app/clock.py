"""One injected clock for the whole application.

On the robot time is the process's monotonic clock; in simulation it is a virtual clock that
only moves when the runtime (or a test) advances it, so ten simulated minutes run in
milliseconds and nothing in the simulator ever sleeps for real. Every component that needs
"now" or "wait" takes a :class:`Clock` instead of calling :mod:`time` itself.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """What the application needs of time: a monotonic reading and a way to let time pass."""

    def now(self) -> float:
        """Seconds on a monotonic scale (the origin is arbitrary)."""
        ...

    def sleep(self, seconds: float) -> None:
        """Let ``seconds`` pass (really on the robot, virtually in simulation)."""
        ...

    @property
    def is_virtual(self) -> bool:
        """True when time only moves on :meth:`sleep`/:meth:`advance` (simulation)."""
        ...


class MonotonicClock:
    """Real time, from :func:`time.monotonic`; used on the robot."""

    is_virtual = False

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class VirtualClock:
    """Simulated time that moves only when told to.

    ``sleep`` advances the clock instead of waiting, so code written against :class:`Clock`
    runs unchanged and instantly in simulation. Thread-safe: the simulated Roomba and the
    runtime may read it from different threads.
    """

    is_virtual = True

    def __init__(self, start: float = 0.0) -> None:
        self._now = float(start)
        self._lock = threading.Lock()

    def now(self) -> float:
        # no lock: reading one attribute is atomic, and ``advance`` replaces the float
        # whole (the loop reads the clock a dozen times per tick)
        return self._now

    def advance(self, seconds: float) -> float:
        """Move time forward by ``seconds`` (must be >= 0); returns the new reading."""
        if seconds < 0:
            raise ValueError(f"a virtual clock cannot go back in time (advance by {seconds})")
        with self._lock:
            self._now += seconds
            return self._now

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.advance(seconds)
