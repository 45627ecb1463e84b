"""Running attribute samplers: the sampler protocol, time budgets, normalisation, faults.

A **sampler** is what a plugin's ``affecta_attributes`` hook returns: one attribute the robot
can measure. Its measuring cycle fits a behaviour-tree tick and never blocks:

``start(robot, clock)``
    Begin one sample. ``robot`` is the device bundle (:func:`app.hardware.build_robot`:
    ``robot.base``, ``robot.camera``, ``robot.microphone``, ...), ``clock`` the injected
    :class:`~app.clock.Clock`. Keep per-sample state here, not in ``__init__``.
``poll()``
    Called once per tick until it returns a reading; ``None`` means "still measuring". The
    runtime advances the clock and the robot between polls, so a sampler measures time with
    ``clock.now()`` and never sleeps.
``cancel()``
    Stop now (motors off, windows closed); called when the budget runs out, the sample is
    abandoned or the sampler faulted. Must be safe to call at any time, twice.

Attributes (class or instance):

``name``
    Unique snake_case name (``time_of_drive``); the config section is ``[attributes.NAME]``.
``unit``
    What the raw reading is in, for people (``"s"``, ``"dBFS"``).
``bounds``
    ``(low, high)``: a raw reading ``low`` normalises to 0 and ``high`` to 1; readings outside
    are clipped (and logged). For a multi-dimensional sampler one pair applies to every
    dimension, or give one pair per dimension.
``weight``
    Default importance weight in the map's distance (the config may override it).
``dimensions`` (optional, default ``()``)
    Empty: ``poll`` returns one number, and the map has one dimension named ``NAME``.
    Otherwise ``poll`` returns a tuple with one number per entry, and the map gets the
    dimensions ``NAME.DIM``. The attribute's weight applies to each of them.
``enabled`` (optional, default ``True``), ``budget_s`` (optional, default
:data:`DEFAULT_BUDGET_S`)
    Defaults for the config keys of the same name.

**Circular quantities** (a hue, a compass heading) must not be one raw angle: 359 degrees and
1 degree are neighbours, but as numbers they are as far apart as they can be. Declare
``dimensions = ("cos", "sin")``, ``bounds = (-1.0, 1.0)`` and return :func:`on_circle`; the
normalisation then places the angle on a circle of diameter 1 in the map's [0, 1] square, so
the map's squared distance is a monotone function of the angle between two readings, and the
farthest two readings (opposite angles) are exactly as far apart as a scalar attribute's 0
and 1.

**Faults stay inside the plugin**: :class:`SampleRun` calls every sampler method through a
guard. A sampler that raises (anything but a Ctrl-C or SIGTERM: :func:`is_interrupt`), returns
NaN, inf or a wrong type, or runs past its budget is logged with its plugin's name, is
cancelled, and its attribute is missing (NaN) in that sample; the others are measured as usual.
What the log says of a plugin's exception or reading is bounded (:func:`describe_exception`,
:func:`short_repr`): a message megabytes long, or one whose ``__str__`` raises, is the plugin's
fault too, and must neither flood the log nor crash the app.
"""

from __future__ import annotations

import logging
import math
import re
import reprlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from app.clock import Clock
from app.stopping import is_interrupt

log = logging.getLogger(__name__)

#: Seconds (on the robot's clock) one sample may take when neither sampler nor config says.
DEFAULT_BUDGET_S = 60.0

#: What a sampler's ``poll`` returns once done: one number, or one per dimension.
Reading = float | tuple[float, ...]

#: A sampler's and a dimension's name (``fullmatch``: ``$`` would let a trailing newline in).
_NAME_RE = re.compile(r"[a-z][a-z0-9_]*")

#: The most characters of a plugin's value (a reading, a declaration) an error message shows.
REPR_LIMIT = 80
#: The most characters of a plugin's exception message (or a fault's reason) a log line shows.
TEXT_LIMIT = 300


@runtime_checkable
class Sampler(Protocol):
    """One measurable attribute, as a plugin provides it (see the module docstring)."""

    name: str
    unit: str
    bounds: tuple[float, float] | tuple[tuple[float, float], ...]
    weight: float

    def start(self, robot: Any, clock: Clock) -> None:
        """Begin one sample."""
        ...

    def poll(self) -> Reading | None:
        """The reading once the sample is complete, else None."""
        ...

    def cancel(self) -> None:
        """Stop measuring now; idempotent."""
        ...


class SamplerError(ValueError):
    """A sampler does not follow the protocol (bad name, unit, bounds, weight, ...)."""


# --------------------------------------------------------------------------------------------
# A plugin's exceptions and values, as the app's messages show them


def exception_text(exc: BaseException, limit: int = TEXT_LIMIT) -> str:
    """The message of a plugin's exception, at most ``limit`` characters (and a note of the
    length), and never raising: ``str()``, else ``repr()``, else ``<unprintable TypeName>``.

    A message is the plugin's code too: its ``__str__`` may raise (it reads an attribute its
    ``__init__`` never set), or the message may be megabytes long, and either must not crash
    the app or flood the log while it says that the plugin failed.
    """
    try:
        return shorten(str(exc), limit)
    except BaseException as failed:
        if is_interrupt(failed):
            raise
        note = f" (its __str__ raised {type(failed).__name__})"
    try:
        return shorten(repr(exc), limit) + note
    except BaseException as failed:
        if is_interrupt(failed):
            raise
        return f"<unprintable {type(exc).__name__}>{note}"


def describe_exception(exc: BaseException, limit: int = TEXT_LIMIT) -> str:
    """``TypeName: message`` (just ``TypeName`` for an empty message) of a plugin's exception,
    bounded as :func:`exception_text` bounds it; what every message about a plugin's failure
    says, so each is safe to format and to log."""
    text = exception_text(exc, limit)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class _BoundedRepr(reprlib.Repr):
    """:mod:`reprlib` (a container shows its first few items, a string its first characters,
    so a reading of five million numbers costs a few items' ``repr``) with bytes cut before
    their ``repr`` too, and an int too long for ``repr`` (over 4300 digits) said by its size."""

    def repr_bytes(self, x: bytes, level: int) -> str:
        if len(x) <= self.maxstring:
            return repr(x)
        return repr(x[: self.maxstring]) + "..."

    def repr_int(self, x: int, level: int) -> str:
        try:
            return super().repr_int(x, level)
        except ValueError:  # (Python refuses to write out an int that long)
            return f"<an int of {x.bit_length()} bits>"


_REPR = _BoundedRepr()
_REPR.maxlevel = 3
_REPR.maxtuple = _REPR.maxlist = _REPR.maxarray = _REPR.maxdeque = 8
_REPR.maxdict = _REPR.maxset = _REPR.maxfrozenset = 8
_REPR.maxstring = _REPR.maxlong = _REPR.maxother = REPR_LIMIT


def short_repr(value: Any, limit: int = REPR_LIMIT) -> str:
    """``repr(value)`` of a plugin's value (a reading, a declaration), at most ``limit``
    characters, for a message: cheap whatever the size of ``value``, and never raising."""
    try:
        text = _REPR.repr(value)
    except BaseException as failed:
        if is_interrupt(failed):
            raise
        text = f"<unprintable {type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def shorten(text: str, limit: int = TEXT_LIMIT) -> str:
    """``text`` cut to ``limit`` characters, saying how long it was: a message from a plugin
    (or about one) in a log line."""
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text)} characters)"


def on_circle(angle: float, period: float = 2 * math.pi) -> tuple[float, float]:
    """An angle as ``(cos, sin)``; ``period`` is a full turn in the angle's unit (180 for an
    OpenCV hue, 360 for degrees). Pair it with ``bounds = (-1.0, 1.0)``."""
    if not (math.isfinite(angle) and math.isfinite(period) and period > 0):
        raise ValueError(f"on_circle needs a finite angle and period > 0, got {angle}, {period}")
    theta = 2 * math.pi * angle / period
    return math.cos(theta), math.sin(theta)


def from_circle(cos: float, sin: float, period: float = 2 * math.pi) -> float:
    """The angle in [0, period) of a point from :func:`on_circle` (inverse, for display)."""
    return (math.atan2(sin, cos) / (2 * math.pi) * period) % period


def normalise(value: float, low: float, high: float) -> tuple[float, bool]:
    """``value`` mapped linearly so ``low`` -> 0 and ``high`` -> 1, clipped to [0, 1].

    Returns ``(normalised, clipped)``.
    """
    x = (value - low) / (high - low)
    if x < 0.0:
        return 0.0, True
    if x > 1.0:
        return 1.0, True
    return x, False


# --------------------------------------------------------------------------------------------
# An attribute: a sampler with its effective settings


@dataclass(frozen=True)
class Attribute:
    """A sampler as the app uses it: its plugin, and the settings the config resolved."""

    sampler: Any
    plugin: str
    name: str
    unit: str
    dimensions: tuple[str, ...]
    #: One (low, high) pair per map dimension.
    bounds: tuple[tuple[float, float], ...]
    weight: float
    enabled: bool
    budget_s: float

    @property
    def map_dimensions(self) -> tuple[str, ...]:
        """The names of this attribute's dimensions in the context map."""
        if not self.dimensions:
            return (self.name,)
        return tuple(f"{self.name}.{d}" for d in self.dimensions)

    @property
    def display_bounds(self) -> list[float] | list[list[float]]:
        """Bounds as plain data: one pair, or one per dimension when they differ."""
        if len(set(self.bounds)) == 1:
            return list(self.bounds[0])
        return [list(b) for b in self.bounds]


def check_sampler(
    sampler: Any,
) -> tuple[str, str, tuple[str, ...], tuple[tuple[float, float], ...]]:
    """Check a sampler's declarations; return ``(name, unit, dimensions, bounds per dim)``.

    Raises :class:`SamplerError` naming the first problem.
    """
    name = getattr(sampler, "name", None)
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise SamplerError(
            f"a sampler's name must be snake_case (like 'light_level'), got {short_repr(name)}"
        )
    for method in ("start", "poll", "cancel"):
        if not callable(getattr(sampler, method, None)):
            raise SamplerError(f"sampler {name!r} has no {method}() method")
    unit = getattr(sampler, "unit", None)
    if not isinstance(unit, str):
        raise SamplerError(f"sampler {name!r}: unit must be a string, got {short_repr(unit)}")
    declared = getattr(sampler, "dimensions", ()) or ()
    if isinstance(declared, str | bytes) or not isinstance(declared, Sequence):
        raise SamplerError(
            f"sampler {name!r}: dimensions must be a tuple of names (like ('cos', 'sin'); "
            f"a single name needs its comma: ('cos',)), got {short_repr(declared)}"
        )
    dims = tuple(declared)
    for d in dims:
        if not isinstance(d, str) or not _NAME_RE.fullmatch(d):
            raise SamplerError(
                f"sampler {name!r}: dimension names must be snake_case, got {short_repr(d)}"
            )
    if len(set(dims)) != len(dims):
        raise SamplerError(
            f"sampler {name!r}: dimension names must be unique, got {short_repr(dims)}"
        )
    bounds = expand_bounds(getattr(sampler, "bounds", None), max(1, len(dims)), name)
    weight = getattr(sampler, "weight", None)
    check_weight(weight, f"sampler {name!r}")
    return name, unit, dims, bounds


def check_weight(weight: Any, what: str) -> float:
    if isinstance(weight, bool) or not isinstance(weight, int | float):
        raise SamplerError(f"{what}: weight must be a number, got {short_repr(weight)}")
    if not (math.isfinite(weight) and weight >= 0):
        raise SamplerError(f"{what}: weight must be finite and >= 0, got {short_repr(weight)}")
    return float(weight)


def expand_bounds(bounds: Any, n: int, name: str) -> tuple[tuple[float, float], ...]:
    """One ``(low, high)`` pair for each of ``n`` dimensions, checked."""

    def pair(b: Any) -> tuple[float, float]:
        try:
            low, high = (float(b[0]), float(b[1]))
            if len(b) != 2:
                raise TypeError
        except (TypeError, ValueError, IndexError):
            raise SamplerError(
                f"sampler {name!r}: bounds must be (low, high), or one such pair for each of "
                f"its {n} dimensions, got {short_repr(bounds)}"
            ) from None
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise SamplerError(
                f"sampler {name!r}: bounds need finite low < high, got {short_repr(bounds)}"
            )
        return low, high

    def is_pairs(value: Any) -> bool:
        return (
            isinstance(value, Sequence)
            and not isinstance(value, str)
            and bool(value)
            and all(isinstance(b, Sequence) and not isinstance(b, str) for b in value)
        )

    if is_pairs(bounds):
        if len(bounds) != n:
            raise SamplerError(
                f"sampler {name!r}: {len(bounds)} bounds pairs for its {n} dimension(s), "
                f"got {short_repr(bounds)}"
            )
        return tuple(pair(b) for b in bounds)
    return (pair(bounds),) * n


# --------------------------------------------------------------------------------------------
# Running samplers


@dataclass(frozen=True)
class Sample:
    """One measurement of every attribute: the readings and the map's input vector.

    ``raw`` and ``vector`` are what :meth:`app.memory.Memory.observe` takes.
    """

    #: Raw reading per map dimension (None = missing).
    raw: dict[str, float | None]
    #: Normalised vector in map-dimension order, NaN where missing.
    vector: NDArray[np.float64]
    #: The map dimension names, in vector order.
    dimensions: tuple[str, ...]
    #: Attribute name -> why it is missing (fault, budget), for attributes that are.
    faults: dict[str, str]

    @property
    def complete(self) -> bool:
        return not self.faults


def attribute_of(dimension: str) -> str:
    """The attribute a map dimension belongs to: ``NAME`` of ``NAME`` or ``NAME.PART``."""
    return dimension.split(".", 1)[0]


def map_dimensions(attributes: Sequence[Attribute]) -> tuple[str, ...]:
    """The map dimensions of ``attributes``, in order."""
    return tuple(d for a in attributes for d in a.map_dimensions)


def map_weights(attributes: Sequence[Attribute]) -> list[float]:
    """The map's weight per dimension (each of an attribute's dimensions gets its weight)."""
    return [a.weight for a in attributes for _ in a.map_dimensions]


class SettingsError(ValueError):
    """What a plugin's hook raises to refuse its own settings (``[attributes.NAME.settings]``):
    the app shows it as a config error at that key (exit 2) instead of taking the plugin for
    broken, so a typo in a setting is said, never turned into a missing attribute. While the
    config has no settings for it at all (a required one is missing), the plugin is listed
    with the error instead, as a broken one: there is no typo to point at, and the other
    plugins must still be listed."""

    def __init__(self, attribute: str, message: str) -> None:
        self.attribute = attribute
        super().__init__(message)


class Unavailable:
    """Stands in for an attribute a stored map has and no loaded plugin measures now (its
    plugin failed to load, was uninstalled, or the attribute is disabled): every sample has it
    missing, as a sampler fault would, so the robot goes on with what it can measure and the
    map keeps its layout. ``reason`` is logged once, when the stand-in is made."""

    unit = ""

    def __init__(self, name: str, dimensions: tuple[str, ...], reason: str) -> None:
        self.name = name
        self.dimensions = dimensions
        self.reason = reason
        self.bounds = (0.0, 1.0)

    def start(self, robot: Any, clock: Clock) -> None:  # never called: SampleRun skips it
        """Nothing to start."""

    def poll(self) -> Reading | None:
        return None

    def cancel(self) -> None:
        """Nothing to stop."""


class _Guard:
    """Calls a sampler's methods, turning anything it raises into a logged fault.

    Anything means any :class:`BaseException` (``asyncio.CancelledError`` from a plugin's
    event loop is one that is not an :class:`Exception`) except a stop (:func:`is_interrupt`):
    Ctrl-C and SIGTERM must still break out of a plugin that hangs. What the fault says is
    bounded (:func:`describe_exception`), as it goes to the log and to the sample's faults.
    """

    def __init__(self, attribute: Attribute) -> None:
        self.attribute = attribute

    def call(self, method: str, *args: Any) -> tuple[bool, Any]:
        try:
            return True, getattr(self.attribute.sampler, method)(*args)
        except BaseException as exc:  # a plugin's bug must not stop the robot
            if is_interrupt(exc):
                raise
            if isinstance(exc, SystemExit):  # sys.exit() ends the sample, not the app
                problem = f"{method}() called sys.exit({short_repr(exc.code)})"
                detail = "; ignored"
            else:
                problem = f"{method}() raised {describe_exception(exc)}"
                detail = ""
            log.error(
                "plugin %s: attribute %s: %s%s",
                self.attribute.plugin,
                self.attribute.name,
                problem,
                detail,
                exc_info=log.isEnabledFor(logging.DEBUG),
            )
            return False, problem


def check_reading(attribute: Attribute, value: Any) -> tuple[float, ...]:
    """The reading as one finite float per dimension; ValueError says what is wrong."""
    n = len(attribute.map_dimensions)
    if attribute.dimensions:
        if not isinstance(value, tuple | list) or len(value) != n:
            raise ValueError(f"returned {short_repr(value)}, expected a tuple of {n} numbers")
        values = tuple(value)
    else:
        values = (value,)
    out: list[float] = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
            raise ValueError(
                f"returned {short_repr(value)} ({type(v).__name__}), expected a number"
            )
        try:
            f = float(v)
        except OverflowError:  # an int beyond any float (10**400, say)
            raise ValueError(f"returned {short_repr(value)}, too large for a number") from None
        if not math.isfinite(f):
            raise ValueError(f"returned {short_repr(value)}, which is not finite")
        out.append(f)
    return tuple(out)


def _stop_base(robot: Any) -> None:
    """Stop the drive base, if the robot has one; never raises (it runs after a fault)."""
    base = getattr(robot, "base", None)
    stop = getattr(base, "stop", None)
    if stop is None:
        return
    try:
        stop()
    except Exception:
        log.exception("could not stop the drive base after a sampler fault")


class SampleRun:
    """One sample of every attribute, measured one after another, tick by tick.

    The attributes share the robot's body (one drives, one needs it still), so they run in
    turn. ``poll`` does one step of work and returns the :class:`Sample` once every attribute
    has a reading, failed, or ran out of budget; ``cancel`` stops the current sampler.
    Budgets are measured on the injected clock, so a sampler that never finishes costs its
    budget of (virtual) time and nothing more.
    """

    def __init__(self, attributes: Sequence[Attribute], robot: Any, clock: Clock) -> None:
        if not attributes:
            raise ValueError("a sample needs at least one enabled attribute")
        self._attributes = tuple(attributes)
        self._robot = robot
        self._clock = clock
        self._index = 0
        self._started_at: float | None = None
        self._readings: dict[str, tuple[float, ...] | None] = {}
        self._faults: dict[str, str] = {}
        self._result: Sample | None = None
        self._cancelled = False
        #: The attribute whose sampler was called last (the one a slow or stuck tick ran).
        self.last_called: Attribute | None = None

    @property
    def dimensions(self) -> tuple[str, ...]:
        return map_dimensions(self._attributes)

    @property
    def current(self) -> Attribute | None:
        """The attribute being measured now (None when done)."""
        return self._attributes[self._index] if self._index < len(self._attributes) else None

    def poll(self) -> Sample | None:
        """Advance the current sampler by one tick; the sample once all are done."""
        if self._result is not None:
            return self._result
        if self._cancelled:
            raise RuntimeError("this sample run was cancelled")
        attribute = self.current
        if attribute is not None:
            self._step(attribute)
        if self.current is None:
            self._result = self._finish()
        return self._result

    def cancel(self) -> None:
        """Abandon the sample: the running sampler is cancelled. Idempotent."""
        if self._result is not None or self._cancelled:
            return
        self._cancelled = True
        attribute = self.current
        if attribute is not None and self._started_at is not None:
            _Guard(attribute).call("cancel")

    def _step(self, attribute: Attribute) -> None:
        self.last_called = attribute
        if isinstance(attribute.sampler, Unavailable):  # (said at start; quietly missing)
            self._readings[attribute.name] = None
            self._faults[attribute.name] = attribute.sampler.reason
            self._next()
            return
        guard = _Guard(attribute)
        if self._started_at is None:
            self._started_at = self._clock.now()
            ok, problem = guard.call("start", self._robot, self._clock)
            if not ok:
                self._fail(attribute, problem, cancel=True)
                return
        ok, value = guard.call("poll")
        if not ok:
            self._fail(attribute, value, cancel=True)
            return
        if value is None:
            elapsed = self._clock.now() - self._started_at
            if elapsed > attribute.budget_s:
                log.error(
                    "plugin %s: attribute %s: no reading within its budget of %gs; cancelled",
                    attribute.plugin,
                    attribute.name,
                    attribute.budget_s,
                )
                self._fail(attribute, f"over its budget of {attribute.budget_s:g}s", cancel=True)
            return
        try:
            reading = check_reading(attribute, value)
        except ValueError as exc:
            log.error("plugin %s: attribute %s: poll() %s", attribute.plugin, attribute.name, exc)
            self._fail(attribute, f"poll() {exc}", cancel=True)
            return
        self._readings[attribute.name] = reading
        if getattr(getattr(self._robot, "base", None), "moving", False):
            # the next sampler must find the robot as its contract says: nobody else drives
            log.warning(
                "plugin %s: attribute %s left the wheels running; stopped them",
                attribute.plugin,
                attribute.name,
            )
            _stop_base(self._robot)
        self._next()

    def _fail(self, attribute: Attribute, problem: str, *, cancel: bool) -> None:
        if cancel:
            _Guard(attribute).call("cancel")
        _stop_base(self._robot)  # whatever the faulty sampler left running, the wheels stop
        self._readings[attribute.name] = None
        self._faults[attribute.name] = problem
        self._next()

    def _next(self) -> None:
        self._index += 1
        self._started_at = None

    def _finish(self) -> Sample:
        raw: dict[str, float | None] = {}
        vector: list[float] = []
        for attribute in self._attributes:
            reading = self._readings.get(attribute.name)
            for i, dim in enumerate(attribute.map_dimensions):
                if reading is None:
                    raw[dim] = None
                    vector.append(math.nan)
                    continue
                value = reading[i]
                raw[dim] = value
                low, high = attribute.bounds[i]
                x, clipped = normalise(value, low, high)
                if clipped:
                    log.warning(
                        "plugin %s: %s reading %g %s is outside its bounds [%g, %g]; clipped to %g",
                        attribute.plugin,
                        dim,
                        value,
                        attribute.unit,
                        low,
                        high,
                        x,
                    )
                vector.append(x)
        return Sample(
            raw=raw,
            vector=np.array(vector, dtype=np.float64),
            dimensions=self.dimensions,
            faults=dict(self._faults),
        )


__all__ = [
    "DEFAULT_BUDGET_S",
    "Attribute",
    "Reading",
    "Sample",
    "SampleRun",
    "Sampler",
    "SamplerError",
    "SettingsError",
    "Unavailable",
    "check_reading",
    "check_sampler",
    "describe_exception",
    "exception_text",
    "from_circle",
    "map_dimensions",
    "map_weights",
    "normalise",
    "on_circle",
    "short_repr",
    "shorten",
]
