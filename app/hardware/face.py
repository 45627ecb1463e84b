"""The robot's face: which expression it shows, at which intensity, and who is told.

Every backend validates the same way and keeps a list of listeners, so a later browser face
page (a web server pushing changes to the page) only has to :meth:`subscribe`. The log backend
is the robot's default until that page exists; the simulated one records the sequence with
clock times, for tests and the experiment log.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

from app.clock import Clock
from app.hardware.interfaces import EXPRESSIONS, MAX_INTENSITY, FaceListener
from app.hardware.recent import Recent

log = logging.getLogger(__name__)


def check_expression(expression: str, intensity: int) -> None:
    """Refuse an unknown expression (listing the known ones) or an intensity outside 0..3."""
    if expression not in EXPRESSIONS:
        raise ValueError(f"unknown expression {expression!r}; known: {', '.join(EXPRESSIONS)}")
    if isinstance(intensity, bool) or not isinstance(intensity, int):
        raise TypeError(f"intensity must be an integer 0..{MAX_INTENSITY}, got {intensity!r}")
    if not 0 <= intensity <= MAX_INTENSITY:
        raise ValueError(f"intensity must be in 0..{MAX_INTENSITY}, got {intensity}")


class _ListenedFace:
    """Validation, current state and the listener list shared by every backend."""

    def __init__(self) -> None:
        self._expression = "neutral"
        self._intensity = 0
        self._listeners: list[FaceListener] = []

    @property
    def expression(self) -> str:
        return self._expression

    @property
    def intensity(self) -> int:
        return self._intensity

    def show(self, expression: str, intensity: int) -> None:
        check_expression(expression, intensity)
        self._expression, self._intensity = expression, intensity
        self._changed(expression, intensity)
        for listener in list(self._listeners):
            try:
                listener(expression, intensity)
            except Exception:
                # A broken subscriber (a closed browser tab) must not stop the robot's face.
                log.exception("face listener %r failed", listener)

    def _changed(self, expression: str, intensity: int) -> None:
        """What the backend itself does with a change."""

    def subscribe(self, listener: FaceListener) -> Callable[[], None]:
        self._listeners.append(listener)

        def unsubscribe() -> None:
            if listener in self._listeners:
                self._listeners.remove(listener)

        return unsubscribe

    def close(self) -> None:
        """Forget the listeners; idempotent."""
        self._listeners.clear()


class LogFace(_ListenedFace):
    """Logs each change (INFO): the robot's face until the browser page exists."""

    def _changed(self, expression: str, intensity: int) -> None:
        log.info("face: %s at intensity %d", expression, intensity)


@dataclass(frozen=True)
class Shown:
    """One expression the simulated face showed, and when."""

    time: float
    expression: str
    intensity: int


class SimFace(_ListenedFace):
    """Records every expression with the clock's time in :attr:`history`."""

    def __init__(self, clock: Clock) -> None:
        super().__init__()
        self._clock = clock
        self.history: Recent[Shown] = Recent(50_000)

    def _changed(self, expression: str, intensity: int) -> None:
        self.history.append(Shown(self._clock.now(), expression, intensity))
