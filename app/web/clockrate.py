"""How fast the robot's clock runs against real time, so a browser can count a deadline down.

A question's deadline is on the robot's clock. On the robot that clock is real time, but in
simulation it is a virtual clock that runs as fast as the machine allows, at most ``--pace X``
simulated seconds per real second, or only when a test advances it. A browser counts in real
seconds, so the vote page needs the rate to turn the ``remaining_s`` it was sent into what is
left a moment later. The server is never told the pace, and the pace is only a cap (a slow
machine runs below it), so :class:`ClockRate` measures the rate instead: a background thread
reads both clocks a few times a second, and the rate is the slope over the last few seconds.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

from app.clock import Clock


class ClockRate:
    """Seconds of ``clock`` per real second, measured over the last ``window_s`` real seconds.

    A clock that is not virtual *is* real time: its rate is 1 and nothing is measured. For a
    virtual clock, :meth:`rate` is None until samples span ``min_span_s`` (a server that has
    just started cannot know yet). ``real`` is the real clock (a test passes its own and calls
    :meth:`sample` by hand instead of :meth:`start`).
    """

    def __init__(
        self,
        clock: Clock,
        *,
        real: Callable[[], float] = time.monotonic,
        interval_s: float = 0.25,
        window_s: float = 5.0,
        min_span_s: float = 0.5,
    ) -> None:
        if not 0 < interval_s < window_s:
            raise ValueError(f"need 0 < interval_s < window_s, got {interval_s}, {window_s}")
        self._clock = clock
        self._real = real
        self._interval_s = interval_s
        self._window_s = window_s
        self._min_span_s = min_span_s
        # (real, robot clock) pairs, oldest first; a little more than the window's worth
        self._samples: collections.deque[tuple[float, float]] = collections.deque(
            maxlen=int(window_s / interval_s) + 2
        )
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def measured(self) -> bool:
        """Whether the rate is measured (a virtual clock) rather than 1 by definition."""
        return bool(self._clock.is_virtual)

    def sample(self) -> None:
        """Read both clocks once (the thread does this every ``interval_s``)."""
        pair = (self._real(), self._clock.now())
        with self._lock:
            self._samples.append(pair)

    def rate(self) -> float | None:
        """Robot-clock seconds per real second lately; None while there is too little to tell."""
        if not self.measured:
            return 1.0
        # the newest point is now (so a pause that just began shows), but it is not kept: a
        # burst of calls must not push the older samples, and so the window, out
        newest_real, newest_clock = self._real(), self._clock.now()
        with self._lock:
            inside = [s for s in self._samples if newest_real - s[0] <= self._window_s]
        if not inside:
            return None
        oldest_real, oldest_clock = inside[0]
        span = newest_real - oldest_real
        if span < self._min_span_s:
            return None
        return max(0.0, (newest_clock - oldest_clock) / span)

    def start(self) -> None:
        """Sample in a daemon thread until :meth:`stop` (nothing to do for a real clock)."""
        if not self.measured or self._thread is not None:
            return
        self._stop.clear()
        self.sample()
        self._thread = threading.Thread(target=self._run, name="affecta-web-clock-rate")
        self._thread.daemon = True
        self._thread.start()

    def stop(self) -> None:
        """Stop sampling; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
            self._thread = None

    def _run(self) -> None:
        while not self._stop.wait(self._interval_s):
            self.sample()
