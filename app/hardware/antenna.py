"""The waving antenna: a small DC motor swung back and forth by an oscillating PWM signal.

On the robot the motor hangs on the Create 2's side-brush output (see docs/hardware.md), the
one motor output that takes a *signed* PWM (``[144] PWM Motors``: main brush and side brush
-127..127, vacuum 0..127), so reversing the sign reverses the motor and the antenna wags. The
Open Interface has no waveform command, so the pattern is computed here and resent from
:meth:`update`, which the runtime calls every tick; ``wave`` only starts it and returns.

The commanded PWM is ``round(max_pwm * amplitude * sin(2 pi rate t))``; when the pattern ends
(or on :meth:`stop`) the motor is set to 0. The simulated backend runs the same pattern and
records each command with its time.
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Protocol

from app.clock import Clock
from app.hardware.recent import Recent

log = logging.getLogger(__name__)

#: The OI's limit for a brush motor's PWM magnitude.
OI_MAX_PWM = 127
#: Faster than this a small geared motor only buzzes instead of swinging.
MAX_RATE_HZ = 5.0
MAX_DURATION_S = 600.0


@dataclass(frozen=True)
class WavePattern:
    """A running wave: its settings and when (clock time) it started."""

    amplitude: float
    rate_hz: float
    duration_s: float
    start: float

    def pwm(self, now: float, max_pwm: int) -> int:
        """The PWM to command at ``now`` (0 outside the pattern)."""
        t = now - self.start
        if not 0 <= t < self.duration_s:
            return 0
        return round(max_pwm * self.amplitude * math.sin(2 * math.pi * self.rate_hz * t))


def check_wave(amplitude: float, rate_hz: float, duration_s: float) -> None:
    """Refuse a pattern the motor cannot follow, naming the bad value."""
    if not 0.0 <= amplitude <= 1.0:
        raise ValueError(f"amplitude must be in [0, 1], got {amplitude}")
    if not 0.0 < rate_hz <= MAX_RATE_HZ:
        raise ValueError(f"rate_hz must be in (0, {MAX_RATE_HZ:g}], got {rate_hz}")
    if not 0.0 < duration_s <= MAX_DURATION_S:
        raise ValueError(f"duration_s must be in (0, {MAX_DURATION_S:g}], got {duration_s}")


def check_max_pwm(max_pwm: int) -> None:
    if not 1 <= max_pwm <= OI_MAX_PWM:
        raise ValueError(f"max_pwm must be in 1..{OI_MAX_PWM}, got {max_pwm}")


class _WavingAntenna(ABC):
    """The pattern logic; subclasses say where a PWM value goes (:meth:`_apply`)."""

    def __init__(self, clock: Clock, *, max_pwm: int = 60) -> None:
        check_max_pwm(max_pwm)
        self._clock = clock
        self.max_pwm = max_pwm
        self._pattern: WavePattern | None = None
        self._pwm = 0
        self._refused = False

    @property
    def pattern(self) -> WavePattern | None:
        """The running pattern, or None."""
        return self._pattern

    @property
    def waving(self) -> bool:
        pattern = self._pattern
        return pattern is not None and self._clock.now() - pattern.start < pattern.duration_s

    @property
    def pwm(self) -> int:
        """The PWM last commanded."""
        return self._pwm

    def wave(self, amplitude: float, rate_hz: float, duration_s: float) -> None:
        check_wave(amplitude, rate_hz, duration_s)
        self._pattern = WavePattern(amplitude, rate_hz, duration_s, self._clock.now())
        self.update()

    def stop(self) -> None:
        self._pattern = None
        self._command(0)

    def update(self) -> None:
        pattern = self._pattern
        if pattern is None:
            return
        now = self._clock.now()
        if now - pattern.start >= pattern.duration_s:
            self.stop()
            return
        self._command(pattern.pwm(now, self.max_pwm))

    def _command(self, pwm: int) -> None:
        if pwm == self._pwm:
            return
        try:
            self._apply(pwm)
        except RuntimeError as exc:
            # The base refused (serial link down, port closed): the antenna must not take the
            # tick down with it; the value is resent on the next update.
            if not self._refused:
                log.warning("antenna: the motor output refused PWM %d: %s", pwm, exc)
                self._refused = True
            return
        self._refused = False
        self._pwm = pwm

    @abstractmethod
    def _apply(self, pwm: int) -> None:
        """Send ``pwm`` to the motor."""

    def close(self) -> None:
        """Stop the motor; idempotent."""
        self.stop()


class SimAntenna(_WavingAntenna):
    """Runs the pattern on the clock and records every PWM change as (time, pwm)."""

    def __init__(self, clock: Clock, *, max_pwm: int = 60) -> None:
        super().__init__(clock, max_pwm=max_pwm)
        self.commands: Recent[tuple[float, int]] = Recent(100_000)

    def _apply(self, pwm: int) -> None:
        self.commands.append((self._clock.now(), pwm))


class PwmMotors(Protocol):
    """The part of the Roomba driver the antenna uses (``[144] PWM Motors``)."""

    def pwm_motors(self, main: int, side: int, vacuum: int) -> None: ...


class RoombaPwmAntenna(_WavingAntenna):
    """Drives the antenna motor on the Create 2's side-brush output.

    The main brush and vacuum outputs are held at 0: the OI sets all three together.
    """

    def __init__(self, base: PwmMotors, clock: Clock, *, max_pwm: int = 60) -> None:
        super().__init__(clock, max_pwm=max_pwm)
        self._base = base

    def _apply(self, pwm: int) -> None:
        self._base.pwm_motors(0, pwm, 0)


class NoAntenna:
    """For a robot without an antenna: patterns are accepted, checked and logged, nothing moves."""

    waving = False

    def wave(self, amplitude: float, rate_hz: float, duration_s: float) -> None:
        check_wave(amplitude, rate_hz, duration_s)
        log.debug(
            "no antenna fitted: not waving (%.2f, %.2f Hz, %.1f s)", amplitude, rate_hz, duration_s
        )

    def stop(self) -> None:
        """Nothing to stop."""

    def update(self) -> None:
        """Nothing to drive."""

    def close(self) -> None:
        """Nothing to release."""
