"""Plugin discovery and checking: entry points, autoload switch, refusals and config."""

from __future__ import annotations

import logging
import math
import sys
import textwrap

import pytest

from app import hookimpl
from app.config import ConfigError, config_from_dict
from app.plugins import BUILTIN_PLUGINS, DISABLE_AUTOLOAD_ENV, autoload_enabled, load_plugins

SAMPLER_MODULE = """
from app import hookimpl

class S:
    unit = "{unit}"
    bounds = (0.0, 10.0)
    weight = 1.0

    def __init__(self, name):
        self.name = name

    def start(self, robot, clock):
        pass

    def poll(self):
        return 5.0

    def cancel(self):
        pass

@hookimpl
def affecta_attributes(config):
    return [S(n) for n in {names!r}]
"""


@pytest.fixture
def site(tmp_path, monkeypatch):
    """A directory on sys.path where tests 'install' distributions: a module plus its
    ``.dist-info`` with ``entry_points.txt``, exactly what pip leaves behind."""
    root = tmp_path / "site"
    root.mkdir()
    monkeypatch.syspath_prepend(str(root))

    def install(dist, module, source, *, entry=None, version="1.2.3"):
        (root / f"{module}.py").write_text(textwrap.dedent(source))
        info = root / f"{dist.replace('-', '_')}-{version}.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: {version}\n")
        (info / "entry_points.txt").write_text(f"[affecta]\n{entry or module} = {module}\n")
        return root

    return install


def sampler_source(*names, unit="u"):
    return SAMPLER_MODULE.format(names=list(names), unit=unit)


def only_external(plugins):
    return [p for p in plugins.plugins if p.source not in ("built-in",)]


def test_entry_point_plugin_is_found_with_its_distribution_and_version(site):
    site("affecta-thing", "affecta_thing", sampler_source("thing_size"))
    plugins = load_plugins(autoload=True, builtins=())
    (info,) = only_external(plugins)
    assert (info.name, info.source, info.version, info.module) == (
        "affecta_thing",
        "affecta-thing",
        "1.2.3",
        "affecta_thing",
    )
    assert info.loaded and not info.errors
    assert [a.name for a in info.attributes] == ["thing_size"]
    assert plugins.attributes["thing_size"].plugin == "affecta_thing"


def test_autoload_can_be_turned_off_by_the_environment(site, monkeypatch):
    site("affecta-thing", "affecta_thing", sampler_source("thing_size"))
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "1")
    assert not autoload_enabled()
    assert only_external(load_plugins(builtins=())) == []
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "0")
    assert autoload_enabled()
    assert [p.name for p in only_external(load_plugins(builtins=()))] == ["affecta_thing"]


def test_autoload_off_still_loads_builtins_through_the_same_path(tmp_path, monkeypatch):
    (tmp_path / "my_builtin.py").write_text(sampler_source("inside"))
    monkeypatch.syspath_prepend(str(tmp_path))
    plugins = load_plugins(autoload=False, builtins=(("mine", "my_builtin"),))
    (info,) = plugins.plugins
    assert (info.name, info.source) == ("mine", "built-in")
    assert plugins.manager.has_plugin("mine")  # registered with pluggy like any plugin
    assert list(plugins.attributes) == ["inside"]


def test_an_import_failure_is_logged_and_the_rest_load(site, caplog):
    site("affecta-broken", "affecta_broken", "raise ImportError('needs libfoo')\n")
    site("affecta-fine", "affecta_fine", sampler_source("fine"))
    plugins = load_plugins(autoload=True, builtins=())
    infos = {p.name: p for p in plugins.plugins}
    assert not infos["affecta_broken"].loaded
    assert "needs libfoo" in infos["affecta_broken"].errors[0]
    assert "plugin affecta_broken (affecta-broken): refused" in caplog.text
    assert list(plugins.attributes) == ["fine"]
    assert [p.name for p in plugins.failed] == ["affecta_broken"]


def test_a_builtin_that_fails_to_import_is_contained_too(caplog):
    plugins = load_plugins(autoload=False, builtins=(("ghost", "no_such_module_here"),))
    assert not plugins.plugins[0].loaded
    assert "ModuleNotFoundError" in plugins.plugins[0].errors[0]
    assert plugins.attributes == {}


class Good:
    def __init__(self, *names):
        self.names = names

    @hookimpl
    def affecta_attributes(self, config):
        return [make_sampler(n) for n in self.names]


def make_sampler(name, **attrs):
    class S:
        unit = "u"
        bounds = (0.0, 1.0)
        weight = 1.0

        def start(self, robot, clock):
            pass

        def poll(self):
            return 0.5

        def cancel(self):
            pass

    s = S()
    s.name = name
    for k, v in attrs.items():
        setattr(s, k, v)
    return s


def test_a_hook_that_raises_is_contained(caplog):
    class Raises:
        @hookimpl
        def affecta_attributes(self, config):
            raise KeyError("oops")

    plugins = load_plugins(
        autoload=False, builtins=(), extra=[("raises", Raises()), ("good", Good("g"))]
    )
    infos = {p.name: p for p in plugins.plugins}
    assert "affecta_attributes() raised KeyError" in infos["raises"].errors[0]
    assert "plugin raises (code)" in caplog.text
    assert list(plugins.attributes) == ["g"]


@pytest.mark.parametrize("result", ["abc", 42, {"a": 1}])
def test_a_hook_returning_something_other_than_a_list_is_refused(result):
    class Odd:
        @hookimpl
        def affecta_attributes(self, config):
            return result

    plugins = load_plugins(autoload=False, builtins=(), extra=[("odd", Odd())])
    assert "must return a list of samplers" in plugins.plugins[0].errors[0]


@pytest.mark.parametrize(
    ("attrs", "problem"),
    [
        ({"name": "Light Level"}, "snake_case"),
        ({"name": None}, "snake_case"),
        ({"poll": None}, "no poll() method"),
        ({"unit": 3}, "unit must be a string"),
        ({"bounds": (5.0, 1.0)}, "finite low < high"),
        ({"bounds": "0..1"}, "bounds must be (low, high)"),
        ({"weight": -1.0}, "weight must be finite and >= 0"),
        ({"weight": "heavy"}, "weight must be a number"),
        ({"enabled": "yes"}, "enabled must be true or false"),
        ({"budget_s": 0}, "budget_s must be a finite number > 0"),
        ({"budget_s": math.inf}, "budget_s must be a finite number > 0"),
        ({"dimensions": ("cos", "cos")}, "unique"),
        ({"dimensions": "cos"}, "a single name needs its comma"),  # ("cos") without a comma
        ({"dimensions": 2}, "dimensions must be a tuple of names"),
    ],
)
def test_samplers_breaking_the_protocol_are_refused_with_the_reason(attrs, problem):
    name = attrs.pop("name", "bad")

    class P:
        @hookimpl
        def affecta_attributes(self, config):
            return [make_sampler(name, **attrs), make_sampler("fine")]

    plugins = load_plugins(autoload=False, builtins=(), extra=[("p", P())])
    (error,) = plugins.plugins[0].errors
    assert problem in error
    assert list(plugins.attributes) == ["fine"]  # its well-formed sibling is kept


def test_an_attribute_name_two_plugins_claim_is_measured_by_neither(caplog):
    """Which of two plugins registers first is only their entry points' sort order: if the
    first kept the name, uninstalling or adding an unrelated plugin could hand a learned map
    dimension to another plugin's readings. Neither is measured, and both say why."""
    plugins = load_plugins(
        autoload=False,
        builtins=(),
        extra=[("first", Good("size", "depth")), ("second", Good("size"))],
    )
    infos = {p.name: p for p in plugins.plugins}
    assert [a.name for a in infos["first"].attributes] == ["depth"]  # its other one stays
    assert infos["second"].attributes == ()
    assert infos["second"].errors == (
        "sampler refused: the attribute name 'size' is already registered by plugin 'first'; "
        "rename it",
    )
    assert "another plugin also provides an attribute named 'size'" in infos["first"].errors[0]
    assert list(plugins.attributes) == ["depth"]
    assert "plugin second (code)" in caplog.text and "plugin first:" in caplog.text


def test_a_built_in_attribute_name_stays_the_built_ins():
    plugins = load_plugins(
        autoload=False,
        builtins=(("time_of_drive", "plugins.time_of_drive"),),
        extra=[("impostor", Good("time_of_drive"))],
    )
    assert plugins.attributes["time_of_drive"].plugin == "time_of_drive"
    infos = {p.name: p for p in plugins.plugins}
    assert infos["time_of_drive"].errors == () and infos["impostor"].errors


def test_a_plugin_name_already_taken_is_refused(site):
    site("affecta-clash", "affecta_clash", sampler_source("other"), entry="time_of_drive")
    plugins = load_plugins(autoload=True, builtins=(), extra=[("time_of_drive", Good("t"))])
    (ext,) = [p for p in plugins.plugins if p.source == "affecta-clash"]
    assert ext.loaded
    (code,) = [p for p in plugins.plugins if p.source == "code"]
    assert not code.loaded
    assert "plugin name 'time_of_drive' is already taken" in code.errors[0]
    assert list(plugins.attributes) == ["other"]


def test_config_sets_enabled_weight_bounds_and_budget():
    config = config_from_dict(
        {
            "attributes": {
                "a": {"enabled": False},
                "b": {"weight": 3.5, "bounds": [2.0, 4.0], "budget_s": 9.0},
            }
        }
    )
    plugins = load_plugins(config, autoload=False, builtins=(), extra=[("p", Good("c", "b", "a"))])
    a, b, c = (plugins.attributes[n] for n in "abc")
    assert not a.enabled and b.enabled and c.enabled
    assert (b.weight, b.bounds, b.budget_s) == (3.5, ((2.0, 4.0),), 9.0)
    assert (c.weight, c.bounds) == (1.0, ((0.0, 1.0),))
    assert [x.name for x in plugins.enabled] == ["b", "c"]  # map order: by name
    assert plugins.dimensions == ("b", "c")
    assert plugins.weights == [3.5, 1.0]


def test_config_naming_an_attribute_nobody_provides_is_a_config_error():
    config = config_from_dict({"attributes": {"ceiling": {"weight": 1.0}}}, source="robot.toml")
    with pytest.raises(ConfigError) as info:
        load_plugins(config, autoload=False, builtins=(), extra=[("p", Good("size", "noise"))])
    err = info.value
    assert (err.source, err.key) == ("robot.toml", "attributes.ceiling")
    assert "no plugin provides an attribute 'ceiling'; available: noise, size" in str(err)


def test_a_section_that_may_be_a_failed_plugins_is_ignored_with_a_warning(caplog):
    """With a plugin broken, its own [attributes.NAME] section must not stop the robot: the
    attribute may well be the broken plugin's, so the section is ignored, said loudly."""
    config = config_from_dict({"attributes": {"ceiling": {}}}, source="robot.toml")
    plugins = load_plugins(config, autoload=False, builtins=(("ghost", "no_such_module_here"),))
    assert "ceiling" not in plugins.attributes
    assert "robot.toml: attributes.ceiling: no plugin provides" in caplog.text
    assert "plugins with errors: ghost" in caplog.text


def test_the_builtins_are_the_three_attribute_plugins():
    assert [name for name, _ in BUILTIN_PLUGINS] == ["time_of_drive", "audio_level", "room_colour"]
    assert all(module.startswith("plugins.") for _, module in BUILTIN_PLUGINS)


def test_errors_are_logged_at_error_level(caplog):
    caplog.set_level(logging.ERROR)
    load_plugins(autoload=False, builtins=(("ghost", "no_such_module_here"),))
    assert any(r.levelno == logging.ERROR and "ghost" in r.getMessage() for r in caplog.records)


def test_a_sampler_whose_declaration_raises_is_refused_not_a_crash():
    class Unplugged:
        name = "light_level"
        unit = "lx"
        weight = 1.0

        @property
        def bounds(self):
            raise RuntimeError("light sensor not connected")

        def start(self, robot, clock):
            pass

        def poll(self):
            return 1.0

        def cancel(self):
            pass

    class P:
        @hookimpl
        def affecta_attributes(self, config):
            return [Unplugged(), make_sampler("fine")]

    plugins = load_plugins(autoload=False, builtins=(), extra=[("p", P())])
    (error,) = plugins.plugins[0].errors
    assert "RuntimeError: light sensor not connected" in error
    assert list(plugins.attributes) == ["fine"]


def test_one_module_under_two_entry_points_is_refused_in_one_sentence(site):
    root = site("affecta-thing", "affecta_thing", sampler_source("thing_size"))
    info = next(root.glob("affecta_thing-*.dist-info"))
    (info / "entry_points.txt").write_text(
        "[affecta]\naffecta_thing = affecta_thing\nthing_again = affecta_thing\n"
    )
    plugins = load_plugins(autoload=True, builtins=())
    infos = {p.name: p for p in only_external(plugins)}
    assert list(plugins.attributes) == ["thing_size"]  # the first registration stands
    (error,) = infos["thing_again"].errors
    assert "already registered as plugin 'affecta_thing'" in error
    assert "\n" not in error and "{" not in error  # not pluggy's dump of the registry


class Misspelt:
    @hookimpl
    def affecta_attribute(self, config):  # (no final "s")
        return [make_sampler("size")]


class Unmarked:
    def affecta_attributes(self, config):  # (no @hookimpl)
        return [make_sampler("size")]


class NoHooks:
    def helper(self):
        return 1


@pytest.mark.parametrize(
    ("plugin", "problem"),
    [
        (
            Misspelt(),
            "affecta_attribute is not an affecta hook (the hooks are: affecta_attributes)",
        ),
        (Unmarked(), "affecta_attributes is not marked @hookimpl (from app import hookimpl)"),
        (NoHooks(), "implements no affecta hook (affecta_attributes)"),
    ],
)
def test_a_plugin_that_would_silently_provide_nothing_says_why(plugin, problem, caplog):
    """A hook's name misspelt, its marker forgotten, or the entry point aimed at the wrong
    module: each loads without error and provides no attribute, which nobody would notice."""
    plugins = load_plugins(autoload=False, builtins=(), extra=[("mine", plugin)])
    (info,) = plugins.plugins
    assert info.attributes == () and any(problem in e for e in info.errors), info.errors
    assert problem in caplog.text


def test_a_plugin_that_calls_sys_exit_on_import_is_refused_not_the_end_of_the_app(
    tmp_path, monkeypatch
):
    (tmp_path / "sys_exit_on_import.py").write_text("import sys\nsys.exit(4)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    plugins = load_plugins(autoload=False, builtins=(("quitter", "sys_exit_on_import"),))
    (info,) = plugins.plugins
    assert not info.loaded and "SystemExit" in info.errors[0]


def test_a_plugin_refusing_its_settings_is_a_config_error_and_built_ins_take_none():
    from app.sampling import SettingsError

    class Picky:
        @hookimpl
        def affecta_attributes(self, config):
            raise SettingsError("size", "unknown setting(s) ['frame']")

    given = config_from_dict({"attributes": {"size": {"settings": {"frame": 5}}}})
    with pytest.raises(ConfigError, match=r"attributes\.size\.settings: plugin picky: unknown"):
        load_plugins(given, autoload=False, builtins=(), extra=[("picky", Picky())])
    typo = config_from_dict({"attributes": {"audio_level": {"settings": {"window": 2}}}})
    with pytest.raises(ConfigError, match=r"audio_level\.settings: the built-in audio_level has"):
        load_plugins(typo, autoload=False)


def test_a_plugin_name_two_distributions_claim_loads_neither(site, caplog):
    """Which of two same-named entry points pluggy would take is the order importlib finds
    them in; the other would take over unannounced whenever the first failed to import."""
    site("affecta-vib", "affecta_vib", sampler_source("floor_vibration"), entry="vib")
    site("affecta-vib3", "affecta_vib3", sampler_source("floor_vibration"), entry="vib")
    site("affecta-fine", "affecta_fine", sampler_source("fine"))
    plugins = load_plugins(autoload=True, builtins=())
    claimants = [p for p in plugins.plugins if p.name == "vib"]
    assert sorted(p.source for p in claimants) == ["affecta-vib", "affecta-vib3"]
    for info in claimants:
        assert not info.loaded
        assert "claimed by 2 installed distributions" in info.errors[0]
        assert "affecta-vib (affecta_vib)" in info.errors[0]
        assert "affecta-vib3 (affecta_vib3)" in info.errors[0]
    assert list(plugins.attributes) == ["fine"]
    # neither module was even imported
    assert "affecta_vib" not in sys.modules and "affecta_vib3" not in sys.modules


def test_the_other_claimant_does_not_take_over_when_one_fails_to_import(site):
    site("affecta-vib", "affecta_vib", "raise ImportError('needs libvib')\n", entry="vib")
    site("affecta-vib3", "affecta_vib3", sampler_source("floor_vibration"), entry="vib")
    plugins = load_plugins(autoload=True, builtins=())
    assert "floor_vibration" not in plugins.attributes
    assert all(not p.loaded for p in plugins.plugins if p.name == "vib")


def test_a_hook_that_returns_none_says_so_rather_than_offering_nothing(caplog):
    class Forgot:
        @hookimpl
        def affecta_attributes(self, config):
            [make_sampler("size")]  # (no return)

    plugins = load_plugins(autoload=False, builtins=(), extra=[("forgot", Forgot())])
    (info,) = plugins.plugins
    assert info.attributes == ()
    assert any("returned None" in e for e in info.errors), info.errors
    assert "plugin forgot (code): affecta_attributes() returned None" in caplog.text


def test_two_samplers_of_one_name_from_one_plugin_are_said_as_such():
    class Twice:
        @hookimpl
        def affecta_attributes(self, config):
            return [make_sampler("size"), make_sampler("size")]

    plugins = load_plugins(autoload=False, builtins=(), extra=[("twice", Twice())])
    (info,) = plugins.plugins
    assert [a.name for a in info.attributes] == ["size"]
    assert info.errors == (
        "sampler refused: affecta_attributes() returned two samplers named 'size'; "
        "the first is measured",
    )
    assert list(plugins.attributes) == ["size"]


def test_a_plugin_error_names_the_line_that_raised(site, caplog):
    site("affecta-bad", "affecta_bad", "x = 1\nraise RuntimeError('no device')\n")

    class Raises:
        @hookimpl
        def affecta_attributes(self, config):
            raise KeyError("calibration")

    with caplog.at_level(logging.DEBUG, logger="app.plugins"):
        plugins = load_plugins(autoload=True, builtins=(), extra=[("raises", Raises())])
    infos = {p.name: p for p in plugins.plugins}
    assert infos["affecta_bad"].errors[0].endswith("affecta_bad.py:2)")
    assert "RuntimeError: no device (at " in infos["affecta_bad"].errors[0]
    here = Raises.affecta_attributes.__code__
    assert f"(at {here.co_filename}:{here.co_firstlineno + 2})" in infos["raises"].errors[0]
    assert "Traceback" in caplog.text  # -vv: the whole traceback


def test_an_error_inside_a_library_names_the_plugins_line_that_called_it():
    import json

    class ReadsItsCalibration:
        @hookimpl
        def affecta_attributes(self, config):
            return json.loads("{calibration")  # (a damaged file: json raises, deep inside)

    plugins = load_plugins(autoload=False, builtins=(), extra=[("reads", ReadsItsCalibration())])
    (info,) = plugins.plugins
    here = ReadsItsCalibration.affecta_attributes.__code__
    assert info.errors[0].startswith("affecta_attributes() raised JSONDecodeError")
    assert info.errors[0].endswith(f"(at {here.co_filename}:{here.co_firstlineno + 2})")


def test_an_import_interrupted_names_the_plugin_being_imported(site, caplog):
    site("affecta-vib", "affecta_vib", "raise KeyboardInterrupt  # (a Ctrl-C in a hung import)\n")
    with pytest.raises(KeyboardInterrupt):
        load_plugins(autoload=True, builtins=())
    assert "interrupted while loading plugin affecta_vib (affecta-vib): importing" in caplog.text


def test_an_interrupted_load_names_what_was_being_loaded(caplog):
    class Hangs:
        @hookimpl
        def affecta_attributes(self, config):
            raise KeyboardInterrupt  # (as a Ctrl-C in a hook that waits)

    with pytest.raises(KeyboardInterrupt):
        load_plugins(autoload=False, builtins=(), extra=[("hangs", Hangs())])
    assert "interrupted while loading plugin hangs (code)" in caplog.text


# ---------------------------------------------------------------- a plugin's odd exceptions

SENSOR_ERROR = """
class SensorError(Exception):
    def __init__(self, code):
        super().__init__()
        self.cod = code

    def __str__(self):
        return f"sensor error {self.code}"  # (reads what __init__ never set)
"""


def test_a_hook_exception_whose_str_raises_is_the_plugins_error_not_a_crash(
    site, capsys, monkeypatch
):
    from app.cli import main

    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "0")
    site(
        "affecta-odd",
        "affecta_odd",
        SENSOR_ERROR
        + "from app import hookimpl\n\n"
        + "@hookimpl\ndef affecta_attributes(config):\n    raise SensorError(3)\n",
    )
    assert main(["plugins"]) == 1  # (listed with its error, as any broken plugin)
    out = capsys.readouterr().out
    assert "time_of_drive: unit s" in out  # the others are listed
    assert "  error: affecta_attributes() raised SensorError: SensorError() (its __str__ " in out
    assert "affecta_odd.py:" in out  # (and where it raised)


def test_an_import_exception_whose_str_raises_refuses_the_plugin(site):
    site("affecta-odd-import", "affecta_odd_import", SENSOR_ERROR + "raise SensorError(3)\n")
    plugins = load_plugins(autoload=True)
    (info,) = only_external(plugins)
    assert not info.loaded and "import affecta_odd_import: SensorError: " in info.errors[0]
    assert "time_of_drive" in plugins.attributes


@pytest.mark.parametrize(
    "raise_it", ["import asyncio\nraise asyncio.CancelledError()", "raise GeneratorExit"]
)
def test_an_import_raising_a_base_exception_refuses_the_plugin_not_the_app(site, raise_it):
    module = f"affecta_base_{len(raise_it)}"  # (one module name per case: sys.modules keeps it)
    site("affecta-base", module, raise_it + "\n")
    plugins = load_plugins(autoload=True)
    (info,) = only_external(plugins)
    assert not info.loaded and info.errors[0].startswith(f"cannot import {module}: ")
    assert info.errors[0].split(": ")[1].split(" ")[0] in ("CancelledError", "GeneratorExit")
    assert "time_of_drive" in plugins.attributes  # the built-ins are measured


def test_a_built_in_raising_a_base_exception_on_import_is_refused(tmp_path, monkeypatch):
    (tmp_path / "cancelled_on_import.py").write_text(
        "import asyncio\nraise asyncio.CancelledError\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    plugins = load_plugins(autoload=False, builtins=(("cancelled", "cancelled_on_import"),))
    (info,) = plugins.plugins
    assert not info.loaded and "CancelledError" in info.errors[0]


def test_a_hook_or_a_declaration_raising_a_base_exception_is_the_plugins_error():
    import asyncio

    class Cancelled:
        @hookimpl
        def affecta_attributes(self, config):
            raise asyncio.CancelledError

    class Declares:
        unit = "u"
        bounds = (0.0, 1.0)
        weight = 1.0

        @property
        def name(self):
            raise GeneratorExit

    class OffersIt:
        @hookimpl
        def affecta_attributes(self, config):
            return [Declares()]

    plugins = load_plugins(
        autoload=False, builtins=(), extra=[("cancelled", Cancelled()), ("declares", OffersIt())]
    )
    errors = {p.name: p.errors for p in plugins.plugins}
    assert errors["cancelled"][0].startswith("affecta_attributes() raised CancelledError (at ")
    assert errors["declares"] == ("sampler refused: reading its declarations raised GeneratorExit",)


def test_sigterm_while_a_plugin_loads_at_start_still_stops_the_command(caplog):
    """While a command starts, SIGTERM raises SystemExit (StartupSignals) in whatever runs: a
    plugin's hook that waits must pass it on, not have it taken for the plugin's sys.exit()
    (the command then went on as if nothing had been asked)."""
    import os
    import signal
    import time

    from app.commands._common import StartupSignals

    class Waits:
        @hookimpl
        def affecta_attributes(self, config):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(60)  # (on a device that never answers; the signal breaks in)

    with StartupSignals(), pytest.raises(SystemExit) as stopped:
        load_plugins(autoload=False, builtins=(), extra=[("waits", Waits())])
    assert stopped.value.code == 128 + signal.SIGTERM
    assert "interrupted while loading plugin waits (code)" in caplog.text


def test_a_plugins_own_sys_exit_while_startup_signals_are_on_is_still_its_error():
    class Quits:
        @hookimpl
        def affecta_attributes(self, config):
            sys.exit(143)

    from app.commands._common import StartupSignals

    with StartupSignals():
        plugins = load_plugins(autoload=False, builtins=(), extra=[("quits", Quits())])
    assert plugins.plugins[0].errors[0].startswith("affecta_attributes() raised SystemExit: 143")


def test_a_huge_exception_message_at_load_is_listed_bounded(site, caplog):
    site("affecta-loud", "affecta_loud", 'raise RuntimeError("x" * 10_000_000)\n')
    plugins = load_plugins(autoload=True, builtins=())
    (info,) = plugins.plugins
    assert info.errors[0].startswith("cannot import affecta_loud: RuntimeError: xxx")
    assert "... (10000000 characters) (at " in info.errors[0] and len(info.errors[0]) < 1000
    assert max(len(r.getMessage()) for r in caplog.records) < 1000


def test_a_wrong_return_is_said_in_bounded_length():
    class ReturnsAString:
        @hookimpl
        def affecta_attributes(self, config):
            return "x" * 10_000_000

    plugins = load_plugins(autoload=False, builtins=(), extra=[("odd", ReturnsAString())])
    (error,) = plugins.plugins[0].errors
    assert error.startswith("affecta_attributes() must return a list of samplers, got 'xxx")
    assert len(error) < 1000


# ---------------------------------------------------------------- a plugin not set up yet

NEEDS_A_PORT = """
from app import hookimpl
from app.sampling import SettingsError

@hookimpl
def affecta_attributes(config):
    section = config.attributes.get("humidity")
    if section is None or "port" not in section.settings:
        raise SettingsError("humidity", "setting 'port' is required")
    return []
"""


def test_a_plugin_needing_a_setting_the_config_lacks_is_listed_with_what_to_add(
    site, capsys, monkeypatch
):
    """A SettingsError while the config has no [attributes.NAME.settings] was a config error:
    `affecta plugins` exited 2 listing nothing, for a section nobody wrote."""
    from app.cli import main

    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "0")
    site("affecta-humidity", "affecta_humidity_port", NEEDS_A_PORT, entry="humidity")
    assert main(["plugins"]) == 1  # (as for any plugin with errors)
    out = capsys.readouterr().out
    assert "time_of_drive: unit s" in out and "audio_level: unit dBFS" in out
    assert (
        "humidity 1.2.3 (affecta-humidity: affecta_humidity_port)\n"
        "  error: attributes.humidity.settings: setting 'port' is required; the config "
        "(<defaults>) has no settings for it: add an [attributes.humidity.settings] table with "
        "what the plugin needs\n"
    ) in out


def test_doctor_says_to_add_the_settings_table_not_to_fix_a_section_nobody_wrote(site, monkeypatch):
    from app import doctor
    from app.config import Config

    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "0")
    site("affecta-humidity", "affecta_humidity_doc", NEEDS_A_PORT, entry="humidity")
    check = doctor.check_plugins(Config())
    assert not check.ok
    assert "humidity (affecta-humidity): attributes.humidity.settings: setting 'port' is " in (
        check.detail
    )
    assert "add an [attributes.humidity.settings] table" in check.detail
    assert "fix or remove that [attributes.NAME] section" not in check.line()
    assert check.fix.startswith("add the settings table the error names")


def test_a_plugin_needing_a_setting_the_config_lacks_leaves_the_others_measured():
    from app.sampling import SettingsError

    class NeedsAPort:
        @hookimpl
        def affecta_attributes(self, config):
            raise SettingsError("humidity", "setting 'port' is required")

    weighted = config_from_dict({"attributes": {"humidity": {"weight": 2.0}}})
    plugins = load_plugins(weighted, extra=[("humidity", NeedsAPort())])
    assert set(plugins.attributes) == {"time_of_drive", "audio_level", "room_colour"}
    (error,) = next(p for p in plugins.plugins if p.name == "humidity").errors
    assert error.endswith(
        f"the config ({weighted.source}) has no settings for it: add an "
        "[attributes.humidity.settings] table with what the plugin needs"
    )
    assert plugins.unclaimed_sections == ("humidity",)  # (kept aside: a broken plugin's)


def test_a_plugin_named_in_the_disable_list_is_not_imported_and_is_no_fault(
    site, capsys, monkeypatch
):
    """A plugin that crashes (or hangs) at import is set aside by name, the others kept:
    before, only uninstalling it or dropping every installed plugin did that."""
    from app.cli import main
    from app.plugins import DISABLE_PLUGINS_ENV

    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "0")
    site("affecta-crashy", "affecta_crashy", "raise RuntimeError('no device')\n")
    site("affecta-thing", "affecta_thing", sampler_source("thing_size"))
    monkeypatch.delitem(sys.modules, "affecta_crashy", raising=False)
    assert main(["plugins"]) == 1  # (the crash is a fault while it is not disabled)
    capsys.readouterr()
    monkeypatch.setenv(DISABLE_PLUGINS_ENV, "affecta_crashy, audio_level")
    monkeypatch.delitem(sys.modules, "affecta_crashy", raising=False)
    plugins = load_plugins(autoload=True)
    assert "affecta_crashy" not in sys.modules  # not imported at all
    off = {p.name: p for p in plugins.plugins if p.disabled}
    assert set(off) == {"affecta_crashy", "audio_level"}
    assert not any(p.broken for p in plugins.plugins)
    assert "thing_size" in plugins.attributes and "time_of_drive" in plugins.attributes
    assert "audio_level" not in plugins.attributes  # (a built-in can be disabled too)
    assert main(["plugins"]) == 0
    out = capsys.readouterr().out
    assert (
        f"affecta_crashy 1.2.3 (affecta-crashy: affecta_crashy)  disabled by ${DISABLE_PLUGINS_ENV}"
        in out
    )


def test_a_stored_map_goes_on_with_a_disabled_plugins_attribute_missing(
    tmp_path, monkeypatch, capsys
):
    from app.cli import main
    from app.plugins import DISABLE_PLUGINS_ENV

    state = tmp_path / "state"
    args = ["simulate", "--state", str(state), "--minutes", "2", "--seed", "1", "--people", "0",
            "--mode", "explore", "--no-web", "--quiet"]  # fmt: skip
    assert main(args) == 0
    monkeypatch.setenv(DISABLE_PLUGINS_ENV, "room_colour")
    capsys.readouterr()
    assert main(args) == 0
    from app.store import Store, store_path

    with Store.open(store_path(state), create=False, readonly=True) as store:
        first, second = (store.measurements(run_id=run) for run in (1, 2))
    colour = [d for d in first[0].raw if d.startswith("room_colour")]
    assert colour and all(m.raw[d] is not None for m in first for d in colour)
    assert second and all(m.raw[d] is None for m in second for d in colour)  # missing, kept


@pytest.mark.parametrize("kind", ["wrapper=True", "hookwrapper=True"])
def test_a_wrapper_hook_is_refused_with_why_not_taken_for_a_generator(kind):
    """affecta calls each plugin's hook on its own, not through pluggy's chain: a wrapper's
    generator was reported as "must return a list of samplers, got <generator ...>"."""

    class Wrapping:
        @hookimpl(**{kind.split("=")[0]: True})
        def affecta_attributes(self, config):
            yield
            return []

    plugins = load_plugins(builtins=(), extra=[("wrapping", Wrapping())], autoload=False)
    (info,) = plugins.plugins
    assert info.broken
    assert info.errors[0].startswith("affecta_attributes is a wrapper")
    assert "generator" not in info.errors[0]


def test_the_disable_list_takes_distribution_names_any_case_and_says_what_it_does_not_know(
    site, monkeypatch, caplog
):
    """People type the distribution (``affecta-thing``) or the name in another case; a
    name that matches nothing set nothing aside, silently, and the hang came back."""
    from app import doctor
    from app.config import Config
    from app.plugins import DISABLE_PLUGINS_ENV

    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "0")
    site("affecta-thing", "affecta_thing", sampler_source("thing_size"))
    monkeypatch.setenv(DISABLE_PLUGINS_ENV, "affecta-thing,Time-Of-Drive,tiem_of_drive")
    with caplog.at_level("WARNING", logger="app.plugins"):
        plugins = load_plugins(autoload=True)
    assert {p.name for p in plugins.plugins if p.disabled} == {"affecta_thing", "time_of_drive"}
    (said,) = [r.getMessage() for r in caplog.records if DISABLE_PLUGINS_ENV in r.getMessage()]
    assert "names tiem_of_drive, which no plugin or distribution is called" in said
    check = doctor.check_plugins(Config())
    assert check.ok
    assert f"warning: affecta_thing, time_of_drive disabled by ${DISABLE_PLUGINS_ENV}" in (
        check.detail
    )
