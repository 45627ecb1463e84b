"""Running samplers: normalisation, clipping, circular attributes, budgets and faults."""

from __future__ import annotations

import asyncio
import logging
import math
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from app import hookimpl
from app.clock import VirtualClock
from app.plugins import load_plugins
from app.runtime import StuckTick
from app.sampling import (
    SampleRun,
    check_reading,
    from_circle,
    map_dimensions,
    map_weights,
    normalise,
    on_circle,
)


class Scripted:
    """A sampler that needs ``ticks`` polls, then returns ``value`` (or runs ``action``)."""

    unit = "u"
    weight = 1.0

    def __init__(self, name, value=5.0, *, ticks=3, bounds=(0.0, 10.0), dimensions=(), **kw):
        self.name = name
        self.value = value
        self.ticks = ticks
        self.bounds = bounds
        self.dimensions = dimensions
        self.fail_in = kw.pop("fail_in", None)
        for k, v in kw.items():
            setattr(self, k, v)
        self.calls: list[str] = []

    def _maybe_fail(self, method):
        self.calls.append(method)
        if self.fail_in == method:
            raise RuntimeError(f"broken {method}")

    def start(self, robot, clock):
        self._maybe_fail("start")
        self.left = self.ticks

    def poll(self):
        self._maybe_fail("poll")
        self.left -= 1
        return self.value if self.left <= 0 else None

    def cancel(self):
        self._maybe_fail("cancel")


class Plugin:
    def __init__(self, *samplers):
        self.samplers = list(samplers)

    @hookimpl
    def affecta_attributes(self, config):
        return self.samplers


def attributes(*samplers, config=None):
    plugins = load_plugins(config, builtins=(), autoload=False, extra=[("test", Plugin(*samplers))])
    assert not plugins.plugins[0].errors, plugins.plugins[0].errors
    return plugins.enabled


class Base:
    def __init__(self):
        self.stops = 0

    def stop(self):
        self.stops += 1


class Robot:
    def __init__(self):
        self.base = Base()


def run(attrs, *, tick=0.1, max_ticks=100_000, robot=None):
    clock = VirtualClock()
    robot = robot or Robot()
    sample_run = SampleRun(attrs, robot, clock)
    for _ in range(max_ticks):
        result = sample_run.poll()
        if result is not None:
            return result, clock, robot
        clock.advance(tick)
    raise AssertionError("the sample never finished")


# ---------------------------------------------------------------- normalisation


@pytest.mark.parametrize(
    ("value", "expected", "clipped"),
    [(0.0, 0.0, False), (10.0, 1.0, False), (2.5, 0.25, False), (-3, 0.0, True), (12, 1.0, True)],
)
def test_normalise_maps_bounds_to_unit_interval_and_clips(value, expected, clipped):
    assert normalise(value, 0.0, 10.0) == (pytest.approx(expected), clipped)


def test_normalise_works_for_negative_units_like_dbfs():
    assert normalise(-60.0, -80.0, -20.0)[0] == pytest.approx(1 / 3)


def test_reading_outside_bounds_is_clipped_and_logged_with_the_plugin_name(caplog):
    caplog.set_level(logging.WARNING)
    sample, _, _ = run(attributes(Scripted("loud", 14.0)))
    assert sample.vector.tolist() == [1.0]
    assert sample.raw == {"loud": 14.0}  # the raw reading is kept as measured
    assert "plugin test" in caplog.text and "outside its bounds" in caplog.text


# ---------------------------------------------------------------- circles and dimensions


def test_on_circle_round_trips_and_wraps():
    for hue in (0.0, 17.0, 90.0, 179.0):
        c, s = on_circle(hue, 180)
        assert from_circle(c, s, 180) == pytest.approx(hue)
    assert on_circle(0, 180) == pytest.approx(on_circle(180, 180))
    with pytest.raises(ValueError, match="period"):
        on_circle(1.0, 0)


def test_hue_on_the_circle_makes_wrapping_neighbours_close_in_the_map():
    """Hues 178 and 2 (both red) are closer than 2 and 30, as in the colour wheel."""

    def vec(hue):
        c, s = on_circle(hue, 180)
        return np.array([normalise(c, -1, 1)[0], normalise(s, -1, 1)[0]])

    def d2(a, b):
        return float(np.sum((vec(a) - vec(b)) ** 2))

    assert d2(178, 2) < d2(2, 30)
    # opposite hues are exactly as far apart as a scalar attribute's 0 and 1
    assert d2(0, 90) == pytest.approx(1.0)


def test_multi_dimensional_sampler_gets_one_map_dimension_each_with_the_weight():
    hue = Scripted("hue", (1.0, 0.0), dimensions=("cos", "sin"), bounds=(-1.0, 1.0), weight=2.0)
    tod = Scripted("tod", 5.0)
    attrs = attributes(hue, tod)
    assert map_dimensions(attrs) == ("hue.cos", "hue.sin", "tod")
    assert map_weights(attrs) == [2.0, 2.0, 1.0]
    sample, _, _ = run(attrs)
    assert sample.dimensions == ("hue.cos", "hue.sin", "tod")
    assert sample.vector.tolist() == pytest.approx([1.0, 0.5, 0.5])
    assert sample.raw == {"hue.cos": 1.0, "hue.sin": 0.0, "tod": 5.0}
    assert sample.complete


def test_per_dimension_bounds():
    s = Scripted("xy", (5.0, 50.0), dimensions=("x", "y"), bounds=((0.0, 10.0), (0.0, 100.0)))
    sample, _, _ = run(attributes(s))
    assert sample.vector.tolist() == pytest.approx([0.5, 0.5])


def test_samplers_run_one_after_another_tick_by_tick():
    a, b = Scripted("a", ticks=3), Scripted("b", ticks=5)
    sample, clock, _ = run(attributes(a, b), tick=1.0)
    # a needs 3 polls; b starts on the tick after a finished and needs 5
    assert clock.now() == pytest.approx(7.0)
    assert sample.vector.tolist() == pytest.approx([0.5, 0.5])


# ---------------------------------------------------------------- faults


@pytest.mark.parametrize("method", ["start", "poll"])
def test_a_sampler_raising_is_missing_and_the_others_are_measured(method, caplog):
    bad = Scripted("bad", fail_in=method)
    good = Scripted("good", 2.0)
    sample, _, robot = run(attributes(bad, good))
    assert math.isnan(sample.vector[0]) and sample.vector[1] == pytest.approx(0.2)
    assert sample.raw["bad"] is None and sample.raw["good"] == 2.0
    assert "bad" in sample.faults and f"{method}() raised RuntimeError" in sample.faults["bad"]
    assert f"plugin test: attribute bad: {method}() raised RuntimeError" in caplog.text
    assert "cancel" in bad.calls  # it was told to stop
    assert robot.base.stops >= 1  # and the wheels were stopped whatever it left running


def test_a_sampler_calling_sys_exit_is_a_fault_not_the_end_of_the_app(caplog):
    bad = Scripted("bad", 1.0)
    bad.poll = lambda: sys.exit(3)
    good = Scripted("good", 2.0)
    sample, _, robot = run(attributes(bad, good))
    assert sample.raw["bad"] is None and sample.raw["good"] == 2.0
    assert sample.faults["bad"] == "poll() called sys.exit(3)"
    assert "plugin test: attribute bad: poll() called sys.exit(3)" in caplog.text
    assert robot.base.stops >= 1


def test_a_sampler_raising_in_cancel_too_is_contained(caplog):
    bad = Scripted("bad", fail_in="poll")
    bad.cancel = lambda: (_ for _ in ()).throw(OSError("cannot even cancel"))
    sample, _, robot = run(attributes(bad, Scripted("good")))
    assert sample.raw["bad"] is None and sample.raw["good"] == 5.0
    assert "cancel() raised OSError" in caplog.text
    assert robot.base.stops >= 1


@pytest.mark.parametrize(
    ("value", "problem"),
    [
        (math.nan, "not finite"),
        (math.inf, "not finite"),
        (-math.inf, "not finite"),
        ("5", "expected a number"),
        (True, "expected a number"),
        ([1.0], "expected a number"),
        (np.float64("nan"), "not finite"),
        pytest.param(10**400, "too large for a number", id="an-int-beyond-any-float"),
    ],
)
def test_bad_readings_are_missing_and_logged(value, problem, caplog):
    sample, _, _ = run(attributes(Scripted("bad", value), Scripted("good")))
    assert sample.raw["bad"] is None and math.isnan(sample.vector[0])
    assert problem in sample.faults["bad"]
    assert "plugin test: attribute bad" in caplog.text


def test_a_multi_dimensional_reading_of_the_wrong_length_is_missing():
    s = Scripted("hue", (1.0, 0.0, 3.0), dimensions=("cos", "sin"), bounds=(-1.0, 1.0))
    sample, _, _ = run(attributes(s, Scripted("good")))
    assert sample.raw == {"hue.cos": None, "hue.sin": None, "good": 5.0}
    assert "tuple of 2 numbers" in sample.faults["hue"]


def test_numpy_numbers_are_accepted():
    sample, _, _ = run(attributes(Scripted("a", np.float32(2.5)), Scripted("b", np.int64(3))))
    assert sample.raw == {"a": 2.5, "b": 3.0}


def test_a_sampler_over_its_budget_is_cancelled_and_missing(caplog):
    slow = Scripted("slow", ticks=10**9, budget_s=5.0)
    good = Scripted("good")
    sample, clock, robot = run(attributes(slow, good), tick=0.5)
    assert sample.raw["slow"] is None and sample.raw["good"] == 5.0
    assert "budget" in sample.faults["slow"]
    assert "cancel" in slow.calls
    assert "no reading within its budget of 5s" in caplog.text
    assert robot.base.stops >= 1
    # it cost its budget (plus one tick) of virtual time, then the next sampler ran
    assert 5.0 < clock.now() < 5.0 + 0.5 * 5


def test_config_budget_overrides_the_samplers_own():
    from app.config import config_from_dict

    config = config_from_dict({"attributes": {"slow": {"budget_s": 2.0}}})
    slow = Scripted("slow", ticks=10**9, budget_s=100.0)
    sample, clock, _ = run(attributes(slow, config=config), tick=0.5)
    assert sample.raw["slow"] is None
    assert clock.now() < 3.0


def test_every_attribute_failing_still_yields_a_sample():
    sample, _, _ = run(attributes(Scripted("a", math.nan), Scripted("b", fail_in="start")))
    assert np.isnan(sample.vector).all()
    assert set(sample.faults) == {"a", "b"}


def test_cancel_stops_the_running_sampler_and_is_idempotent():
    s = Scripted("a", ticks=100)
    sample_run = SampleRun(attributes(s), Robot(), VirtualClock())
    assert sample_run.poll() is None
    sample_run.cancel()
    sample_run.cancel()
    assert s.calls.count("cancel") == 1
    with pytest.raises(RuntimeError, match="cancelled"):
        sample_run.poll()


def test_a_sample_needs_an_attribute():
    with pytest.raises(ValueError, match="at least one"):
        SampleRun([], Robot(), VirtualClock())


def test_check_reading_for_scalar_attribute():
    (attr,) = attributes(Scripted("a"))
    assert check_reading(attr, 3) == (3.0,)
    with pytest.raises(ValueError, match="expected a number"):
        check_reading(attr, None)


# ---------------------------------------------------------------- on the simulated robot


class DrivesThenFails:
    """Starts the wheels, then misbehaves: raises, or never finishes."""

    name = "reckless"
    unit = "s"
    bounds = (0.0, 1.0)
    weight = 1.0
    budget_s = 3.0

    def __init__(self, mode):
        self.mode = mode

    def start(self, robot, clock):
        self.robot, self.clock, self.t0 = robot, clock, clock.now()
        robot.base.drive_straight(100)

    def poll(self):
        self.robot.base.drive_straight(100)  # keep-alive: it really keeps driving
        if self.mode == "raise" and self.clock.now() - self.t0 > 1.0:
            raise ZeroDivisionError("bug in the plugin")
        return None

    def cancel(self):
        if self.mode == "raise":
            raise RuntimeError("and its cancel is broken too")


@pytest.mark.parametrize("mode", ["raise", "hang"])
def test_a_faulty_sampler_on_the_simulated_robot_leaves_it_stopped_and_working(mode, caplog):
    from app.testing import measure, simulated_robot
    from plugins.audio_level import AudioLevel
    from plugins.time_of_drive import TimeOfDrive

    with simulated_robot("4x4") as robot:
        start = robot.sim.roomba.pose
        (first,) = measure([DrivesThenFails(mode), AudioLevel()], robot=robot)
        moved = robot.sim.roomba.pose.x - start.x
        wheels_after_fault = robot.sim.roomba.wheel_velocities
        (second,) = measure([TimeOfDrive(seed=1), AudioLevel()], robot=robot)
    assert moved > 0.05  # it really drove before it failed
    assert first.raw["reckless"] is None and "reckless" in first.faults
    assert first.raw["audio_level"] == pytest.approx(-52.0, abs=0.5)
    assert wheels_after_fault == (0, 0)
    assert second.complete and second.raw["time_of_drive"] > 0
    assert "attribute reckless" in caplog.text


def test_a_plugin_that_fails_to_import_leaves_the_builtins_measuring(tmp_path, monkeypatch):
    from app.testing import simulated_robot

    (tmp_path / "broken_plugin.py").write_text("raise RuntimeError('half-installed')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    from app.plugins import BUILTIN_PLUGINS

    plugins = load_plugins(autoload=False, builtins=(*BUILTIN_PLUGINS, ("broken", "broken_plugin")))
    assert [p.name for p in plugins.failed] == ["broken"]
    with simulated_robot("2x3") as robot:
        run_ = SampleRun(plugins.enabled, robot, robot.clock)
        while (sample := run_.poll()) is None:
            robot.clock.advance(0.05)
            robot.poll()
    assert sample.complete and not np.isnan(sample.vector).any()
    assert sample.dimensions == plugins.dimensions


class DrivesThenReads:
    """Drives while it measures and returns its reading with the wheels still turning."""

    name = "careless"
    unit = "s"
    bounds = (0.0, 10.0)
    weight = 1.0
    budget_s = 3.0

    def start(self, robot, clock):
        self.robot, self.clock, self.t0 = robot, clock, clock.now()
        robot.base.drive_straight(100)

    def poll(self):
        if self.clock.now() - self.t0 < 0.5:
            self.robot.base.drive_straight(100)
            return None
        return 0.5  # and forgets to stop

    def cancel(self):
        pass


class StandsStill:
    """Notes whether the wheels turn on each of its polls (it needs the robot still)."""

    name = "still"
    unit = "u"
    bounds = (0.0, 1.0)
    weight = 1.0
    budget_s = 3.0

    def start(self, robot, clock):
        self.roomba, self.polls, self.moving = robot.sim.roomba, 0, []

    def poll(self):
        self.polls += 1
        self.moving.append(self.roomba.wheel_velocities != (0, 0))
        return 0.5 if self.polls >= 5 else None

    def cancel(self):
        pass


def test_a_sampler_that_leaves_the_wheels_running_is_stopped_before_the_next(caplog):
    from app.testing import measure, simulated_robot

    still = StandsStill()
    with simulated_robot("4x4") as robot:
        (sample,) = measure([DrivesThenReads(), still], robot=robot)
    assert sample.raw == {"careless": 0.5, "still": 0.5}
    assert still.moving and not any(still.moving)  # never measured on a moving robot
    assert "attribute careless left the wheels running" in caplog.text


# ---------------------------------------------------------------- a plugin's odd exceptions


class SensorError(Exception):
    """A plugin's exception whose ``__str__`` reads an attribute ``__init__`` never set."""

    def __init__(self, code):
        super().__init__()
        self.cod = code

    def __str__(self):
        return f"sensor error {self.code}"


def test_a_sampler_exception_whose_str_raises_is_missing_not_a_crash(caplog):
    bad = Scripted("bad")
    bad.poll = lambda: (_ for _ in ()).throw(SensorError(5))
    sample, _, robot = run(attributes(bad, Scripted("good", 2.0)))
    assert sample.raw == {"bad": None, "good": 2.0}
    assert sample.faults["bad"].startswith("poll() raised SensorError: SensorError()")
    assert "its __str__ raised AttributeError" in sample.faults["bad"]
    assert "plugin test: attribute bad: poll() raised SensorError" in caplog.text
    assert robot.base.stops >= 1


def _raiser(exc):
    def method(*args):
        raise exc

    return method


@pytest.mark.parametrize("method", ["start", "poll"])
@pytest.mark.parametrize("exc", [asyncio.CancelledError(), GeneratorExit()], ids=type)
def test_a_sampler_raising_a_base_exception_is_missing_not_the_end_of_the_app(method, exc, caplog):
    """asyncio.CancelledError (a plugin's event loop) is no Exception, and used to end the app."""
    bad = Scripted("bad")
    setattr(bad, method, _raiser(exc))
    sample, _, robot = run(attributes(bad, Scripted("good", 2.0)))
    assert sample.raw == {"bad": None, "good": 2.0}
    assert sample.faults["bad"] == f"{method}() raised {type(exc).__name__}"
    assert f"plugin test: attribute bad: {method}() raised {type(exc).__name__}" in caplog.text
    assert robot.base.stops >= 1


def test_a_cancel_raising_a_base_exception_is_contained(caplog):
    bad = Scripted("bad", fail_in="poll")
    bad.cancel = _raiser(asyncio.CancelledError())
    sample, _, _ = run(attributes(bad, Scripted("good")))
    assert sample.raw == {"bad": None, "good": 5.0}
    assert "cancel() raised CancelledError" in caplog.text


@pytest.mark.parametrize("exc", [KeyboardInterrupt(), StuckTick("stuck in a poll")], ids=type)
def test_a_ctrl_c_or_a_stuck_tick_in_a_sampler_still_stops_the_app(exc):
    """Ctrl-C and the loop's SIGTERM handler raise through whatever code runs: a sampler's
    call must pass them on, or a hung plugin could not be interrupted."""
    bad = Scripted("bad")
    bad.poll = _raiser(exc)
    with pytest.raises(type(exc)):
        run(attributes(bad, Scripted("good")))


# ---------------------------------------------------------------- huge readings and messages

#: Generous: a log line about a plugin is a few hundred characters, never megabytes.
LINE_LIMIT = 1000


def longest_line(caplog):
    return max(len(r.getMessage()) for r in caplog.records)


@pytest.mark.parametrize(
    ("value", "dimensions", "says"),
    [
        ([0.5] * 5_000_000, (), "returned [0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, ...] (list)"),
        (tuple([0.5] * 5_000_000), ("a", "b"), "expected a tuple of 2 numbers"),
        ("x" * 10_000_000, (), "expected a number"),
        (10**5000, (), "returned <an int of 16610 bits>, too large for a number"),
    ],
    ids=["list", "tuple", "str", "int"],
)
def test_a_huge_reading_is_missing_and_logged_in_a_line_of_bounded_length(
    value, dimensions, says, caplog
):
    bounds = (0.0, 1.0)
    bad = Scripted("bad", value, ticks=1, dimensions=dimensions, bounds=bounds)
    sample, _, _ = run(attributes(bad, Scripted("good", 2.0)))
    assert sample.raw["good"] == 2.0 and all(
        sample.raw[d] is None for d in sample.raw if d != "good"
    )
    assert says in sample.faults["bad"] and len(sample.faults["bad"]) < LINE_LIMIT
    assert says in caplog.text and longest_line(caplog) < LINE_LIMIT


class Counted:
    """A list item that counts how often it is repr'd."""

    reprs = 0

    def __repr__(self):
        Counted.reprs += 1
        return "Counted()"


def test_saying_a_wrong_reading_reprs_a_few_of_its_items_not_all():
    """Bounding a five-million-item reading's repr after making it still writes 25 MB each
    sample (and the time is blamed on the plugin's poll): only the items shown are repr'd."""
    (attr,) = attributes(Scripted("a"))
    Counted.reprs = 0
    with pytest.raises(ValueError, match=r"returned \[Counted\(\), Counted\(\), .*\.\.\. \(list\)"):
        check_reading(attr, [Counted() for _ in range(10_000)])
    assert Counted.reprs < 20


def test_a_huge_exception_message_is_logged_bounded_once_and_in_the_fault(caplog):
    bad = Scripted("bad")
    bad.poll = _raiser(RuntimeError("x" * 10_000_000))
    sample, _, _ = run(attributes(bad, Scripted("good")))
    fault = sample.faults["bad"]
    assert fault.startswith("poll() raised RuntimeError: xxx") and len(fault) < LINE_LIMIT
    assert fault.endswith("... (10000000 characters)")  # (cut, and says so)
    assert longest_line(caplog) < LINE_LIMIT


def test_measure_says_what_is_missing_in_a_line_of_bounded_length(caplog):
    """The tree's Measure context logs each missing attribute with its reason: once more the
    plugin's message, which must not be written out in full there either."""
    from py_trees.common import Status

    from behaviors.common import init_blackboard
    from behaviors.measure import MeasureContext

    init_blackboard()
    bad = Scripted("bad", ticks=1)
    bad.poll = _raiser(RuntimeError("x" * 10_000_000))
    step = MeasureContext()
    step.services = SimpleNamespace(
        attributes=attributes(bad, Scripted("good", ticks=1)), robot=Robot(), clock=VirtualClock()
    )
    with caplog.at_level(logging.INFO):
        for _ in range(10):
            step.tick_once()
            if step.status != Status.RUNNING:
                break
    assert step.status == Status.SUCCESS  # measured what it could: good
    (line,) = [r.getMessage() for r in caplog.records if r.getMessage().startswith("measure:")]
    assert line.startswith("measure: missing bad (poll() raised RuntimeError: xxx")
    assert len(line) < LINE_LIMIT
    assert longest_line(caplog) < LINE_LIMIT


# ---------------------------------------------------------------- names


@pytest.mark.parametrize(
    ("name", "dimensions"),
    [("light\n", ()), ("hue", ("cos\n", "sin"))],
    ids=["sampler", "dimension"],
)
def test_a_name_ending_in_a_newline_is_refused(name, dimensions):
    """``$`` matches before a trailing newline: 'light\\n' passed for snake_case, and became a
    config section nobody can write and a map dimension with a newline in it."""
    plugin = Plugin(Scripted(name, dimensions=dimensions, bounds=(-1.0, 1.0)))
    plugins = load_plugins(builtins=(), autoload=False, extra=[("test", plugin)])
    (info,) = plugins.plugins
    assert plugins.attributes == {}
    assert len(info.errors) == 1 and "must be snake_case" in info.errors[0], info.errors
