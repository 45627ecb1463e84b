"""The map's attribute layout: fresh maps from plugins, mismatch advice, extending a map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app import hookimpl
from app.clock import VirtualClock
from app.config import config_from_dict
from app.context_map import ContextMap
from app.map_attributes import (
    MapLayoutError,
    attribute_mismatch,
    check_stored_map,
    extend_map,
    extend_store,
    insertion_index,
    new_map_factory,
)
from app.memory import Memory
from app.plugins import load_plugins
from app.store import DB_NAME, Store, StoreError


class S:
    unit = "u"
    bounds = (0.0, 1.0)

    def __init__(self, name, weight=1.0, dimensions=()):
        self.name, self.weight, self.dimensions = name, weight, dimensions

    def start(self, robot, clock):
        pass

    def poll(self):
        return 0.5

    def cancel(self):
        pass


class P:
    def __init__(self, *samplers):
        self.samplers = samplers

    @hookimpl
    def affecta_attributes(self):
        return list(self.samplers)


def plugins_of(*samplers, config=None):
    return load_plugins(config, autoload=False, builtins=(), extra=[("p", P(*samplers))])


def trained_map():
    cm = ContextMap(rows=3, cols=3, n_attributes=1, seed=1, attributes=("tod",), weights=[2.0])
    for x in (0.1, 0.9, 0.5):
        cm.update([x])
    cm.record_vote((0, 0), 2, 1)
    cm.record_vote((2, 2), 0, 3)
    return cm


def test_new_map_factory_uses_the_enabled_attributes_their_weights_and_the_map_config():
    config = config_from_dict(
        {"map": {"rows": 4, "cols": 5, "seed": 3}, "attributes": {"b": {"weight": 0.5}}}
    )
    plugins = plugins_of(S("b"), S("a", 2.0, ("cos", "sin")), config=config)
    cm = new_map_factory(config, plugins)()
    assert cm.shape == (4, 5)
    assert cm.attributes == ("a.cos", "a.sin", "b")
    assert cm.weights.tolist() == [2.0, 2.0, 0.5]


def test_new_map_factory_refuses_when_nothing_is_enabled():
    config = config_from_dict({"attributes": {"a": {"enabled": False}}})
    with pytest.raises(ValueError, match="no attribute is enabled"):
        new_map_factory(config, plugins_of(S("a"), config=config))


def test_extend_map_keeps_what_was_learned_and_adds_the_dimension():
    cm = trained_map()
    before = cm.copy()
    ext = extend_map(cm, "noise", 0.5, fill=0.25)
    assert ext.attributes == ("tod", "noise")
    assert ext.weights.tolist() == [2.0, 0.5]
    assert np.array_equal(ext.vectors[:, :, 0], cm.vectors[:, :, 0])
    assert np.all(ext.vectors[:, :, 1] == 0.25)
    assert np.array_equal(ext.wins, cm.wins) and np.array_equal(ext.votes, cm.votes)
    assert ext.best_behavior((0, 0)) == cm.best_behavior((0, 0)) == 2
    # the original is untouched
    assert cm == before
    # and the new map places full vectors and vectors missing the new attribute alike
    ext.update([0.3, 0.8])
    assert ext.locate([0.3, np.nan]) == ext.locate([0.3, np.nan])


def test_extend_map_random_fill_is_seeded_uniform_and_can_insert_in_the_middle():
    cm = ContextMap(rows=10, cols=10, n_attributes=2, seed=0, attributes=("a", "c"))
    one = extend_map(cm, ("b.cos", "b.sin"), 1.0, index=1, seed=5)
    two = extend_map(cm, ("b.cos", "b.sin"), 1.0, index=1, seed=5)
    assert one.attributes == ("a", "b.cos", "b.sin", "c")
    assert np.array_equal(one.vectors, two.vectors)
    new = one.vectors[:, :, 1:3]
    assert new.min() >= 0 and new.max() < 1 and new.std() > 0.2  # spread, not a constant
    assert np.array_equal(one.vectors[:, :, [0, 3]], cm.vectors)


@pytest.mark.parametrize(
    ("kwargs", "problem"),
    [
        ({"name": "tod"}, "already has"),
        ({"name": ""}, "dimension names"),
        ({"weight": -1.0}, "weight"),
        ({"weight": float("nan")}, "weight"),
        ({"fill": 1.5}, "fill must be in"),
        ({"index": 5}, "index must be in 0..1"),
    ],
)
def test_extend_map_rejects_bad_requests(kwargs, problem):
    args = {"name": "noise", "weight": 1.0, **kwargs}
    with pytest.raises(ValueError, match=problem):
        extend_map(trained_map(), **args)


def test_attribute_mismatch_says_what_is_new_and_what_is_gone():
    assert attribute_mismatch(("a", "b"), ("a", "b")) is None
    m = attribute_mismatch(("a", "old"), ("a", "c.cos", "c.sin"))
    assert m is not None
    assert (m.added, m.removed) == (("c",), ("old",))
    text = m.message("/robot/state")
    assert "affecta map extend --state /robot/state --attribute c --to NEWDIR" in text
    assert "[attributes.c] enabled = false" in text
    assert "old is in the map but not measured now" in text


def test_insertion_index_follows_the_expected_order():
    assert insertion_index(("a", "c"), ("b",), ("a", "b", "c")) == 1
    assert insertion_index(("b", "c"), ("a",), ("a", "b", "c")) == 0
    assert insertion_index(("a",), ("z.cos", "z.sin"), ("a", "z.cos", "z.sin")) == 1


def make_state(path, cm):
    path.mkdir(parents=True)
    store = Store.open(path / DB_NAME)
    run = store.start_run(mode="sim", config={})
    memory = Memory.open(store, new_map_factory=lambda: cm, run_id=run, clock=VirtualClock())
    memory.observe({"tod": 3.0}, [0.4], learn=True, mode="sim")
    memory.record_interaction((1, 1), (0, 1), 1, source="sim", strategy="paper")
    memory.close()


def test_a_stored_map_of_other_attributes_is_refused_with_the_way_forward(tmp_path):
    make_state(tmp_path / "old", trained_map())
    plugins = plugins_of(S("tod", 2.0), S("noise"))
    with (
        Store.open(tmp_path / "old" / DB_NAME, readonly=True, create=False) as store,
        pytest.raises(MapLayoutError) as info,
    ):
        check_stored_map(store, plugins, tmp_path / "old")
    assert "--attribute noise" in str(info.value)
    assert isinstance(info.value, StoreError)  # what the CLI already reports as a user error


def test_extend_store_copies_the_map_with_the_new_attribute_and_leaves_the_old_alone(tmp_path):
    old, new = tmp_path / "old", tmp_path / "new"
    make_state(old, trained_map())
    old_bytes = (old / DB_NAME).read_bytes()
    config = config_from_dict({"map": {"rows": 3, "cols": 3}})
    plugins = plugins_of(S("tod", 2.0), S("noise", 0.5))
    with Store.open(old / DB_NAME, readonly=True, create=False) as store:
        learned = store.latest_map()
    ext = extend_store(old, new, plugins.attributes["noise"], plugins.dimensions, config=config)
    assert (old / DB_NAME).read_bytes() == old_bytes
    assert ext.attributes == ("noise", "tod")  # the configured (sorted) order
    # the new state dir opens with the configured map: no mismatch, votes kept
    factory = new_map_factory(config, plugins)
    with Store.open(new / DB_NAME) as store:
        check_stored_map(store, plugins, new)
        run = store.start_run(mode="sim", config={})
        memory = Memory.open(store, new_map_factory=factory, run_id=run, clock=VirtualClock())
        assert np.array_equal(memory.map.votes, learned.votes)
        assert np.array_equal(memory.map.vectors[:, :, 1], learned.vectors[:, :, 0])
        node = memory.observe({"noise": -50.0, "tod": 3.0}, [0.5, 0.4], learn=True, mode="sim")
        assert node is not None
        memory.close()


def test_extend_store_refuses_an_existing_target_and_a_missing_source(tmp_path):
    make_state(tmp_path / "old", trained_map())
    make_state(tmp_path / "other", trained_map())
    plugins = plugins_of(S("tod", 2.0), S("noise"))
    config = config_from_dict({})
    with pytest.raises(ValueError, match="already holds a store"):
        extend_store(
            tmp_path / "old", tmp_path / "other", plugins.attributes["noise"], (), config=config
        )
    with pytest.raises(ValueError, match="no store in"):
        extend_store(
            tmp_path / "nothing", tmp_path / "x", plugins.attributes["noise"], (), config=config
        )


def _break_audio_level(monkeypatch):
    """The built-in audio_level plugin fails to import, as after an upgrade gone wrong."""
    import importlib

    real_import = importlib.import_module

    def broken(name, *args):
        if name == "plugins.audio_level":
            raise ImportError("a dependency went missing in the upgrade")
        return real_import(name, *args)

    monkeypatch.setattr("app.plugins.importlib.import_module", broken)


def _measure(state, config, count):
    from app.testing import open_runtime

    rt = open_runtime(state, "explore", config=config, people=0)
    try:
        target = rt.counts.measurements + count
        rt.run(until=lambda r: r.counts.measurements >= target, seconds=900)
    finally:
        rt.close()


@pytest.mark.parametrize("how", ["plugin broken", "disabled"])
def test_a_robot_that_learned_with_an_attribute_it_cannot_measure_now_goes_on_without_it(
    tmp_path, monkeypatch, caplog, how
):
    """After an upgrade breaks a plugin (or the config disables its attribute), a robot that
    learned with it must still start: the attribute is missing in each new measurement, the
    map keeps its layout and what it learned, and a warning says why."""

    from app.store import Store, store_path
    from app.testing import quick_config

    state = tmp_path / "state"
    with_audio = quick_config(attributes={"audio_level": {"enabled": True}})
    _measure(state, with_audio, 2)
    if how == "plugin broken":
        _break_audio_level(monkeypatch)
        now = with_audio  # its section still names audio_level: ignored, with a warning
    else:
        now = quick_config(attributes={"audio_level": {"enabled": False}})
    with caplog.at_level("WARNING"):
        _measure(state, now, 2)
    with Store.open(store_path(state), create=False, readonly=True) as store:
        before, after = store.measurements()[:2], store.measurements()[2:]
        assert store.map_attributes() == ("audio_level", "time_of_drive")
    assert len(after) == 2
    assert all(m.raw["audio_level"] is not None for m in before)
    assert all(m.raw["audio_level"] is None and m.raw["time_of_drive"] for m in after)
    assert all(np.isnan(m.vector[0]) and not np.isnan(m.vector[1]) for m in after)
    reason = "no loaded plugin provides it" if how == "plugin broken" else "disabled (by [attri"
    from app.run_summary import format_summary, summarise

    with Store.open(store_path(state), create=False, readonly=True) as store:
        summary = summarise(store, run_id=after[0].run_id)
    assert summary["run"]["missing"] == {"audio_level": 2}  # said after the run, not only logged
    assert "missing: audio_level in 2 of 2 measurements" in format_summary(summary)
    assert f"attribute audio_level is not measured now ({reason}" in caplog.text
    if how == "disabled":  # enabled again, the same map goes on measuring it
        _measure(state, with_audio, 1)
        with Store.open(store_path(state), create=False, readonly=True) as store:
            assert store.measurements()[-1].raw["audio_level"] is not None


def test_a_learned_attribute_normalised_over_other_bounds_now_is_refused_with_the_fix(tmp_path):
    """Bounds turn a reading into the map's [0, 1]: a map learned over [0, 30] s must not go
    on with readings normalised over [0, 20] s. The weights had this check; bounds had not."""
    from app.map_attributes import MapNormalisationError
    from app.store import Store, store_path
    from app.testing import quick_config

    state = tmp_path / "state"
    _measure(state, quick_config(), 1)
    with Store.open(store_path(state), create=False, readonly=True) as store:
        runs = store.totals().runs
        learned = store.latest_measured()["time_of_drive"]
    assert learned["plugin"] == "time_of_drive" and learned["unit"] == "s"
    narrower = quick_config(attributes={"time_of_drive": {"bounds": [0.0, 20.0]}})
    with pytest.raises(MapNormalisationError) as info:
        _measure(state, narrower, 1)
    low, high = learned["bounds"][0]
    assert f"set [attributes.time_of_drive] bounds = [{low}, {high}]" in str(info.value)
    with Store.open(store_path(state), create=False, readonly=True) as store:
        assert store.totals().runs == runs  # refused before a run was recorded
    same = quick_config(attributes={"time_of_drive": {"bounds": [low, high]}})
    _measure(state, same, 1)  # the same numbers, said explicitly: goes on


def test_a_mistake_in_the_users_own_section_is_refused_not_turned_into_a_missing_attribute(
    tmp_path, monkeypatch
):
    """A bounds pair too many for a built-in, or a section for an attribute whose plugin broke
    on a robot with no map of it yet: both are the config's to fix. Neither may start a run
    that makes a new map without the attribute the config asks for."""

    from app.config import ConfigError
    from app.plugins import load_plugins
    from app.testing import quick_config

    two_pairs = {"time_of_drive": {"bounds": [[0.0, 30.0], [0.0, 30.0]]}}
    with pytest.raises(ConfigError, match=r"attributes\.time_of_drive\.bounds: .*2 bounds pairs"):
        load_plugins(quick_config(attributes=two_pairs))
    _break_audio_level(monkeypatch)
    refused = r"attributes\.audio_level: no plugin provides an attribute 'audio_level'"
    with pytest.raises(ConfigError, match=refused):
        _measure(tmp_path / "fresh", quick_config(attributes={"audio_level": {"enabled": True}}), 1)
    assert not (tmp_path / "fresh" / "affecta.db").exists()


def test_an_extended_map_keeps_the_bounds_check_and_its_order_for_missing_attributes(
    tmp_path, capsys
):
    """map extend copies how the kept dimensions were measured (a bounds change after it is
    refused as before it), and places the new dimension where a run that has some of the
    map's attributes missing will expect it."""
    from app.cli import main
    from app.config import to_toml
    from app.map_attributes import MapNormalisationError
    from app.store import Store, store_path
    from app.testing import quick_config

    learned = tmp_path / "learned"
    colour = {"room_colour": {"enabled": True}}  # (quick_config measures time_of_drive only)
    _measure(learned, quick_config(attributes=colour), 1)
    config = tmp_path / "extend.toml"  # room colour now off, audio level added
    off = {"enabled": False}
    config.write_text(to_toml({"attributes": {"room_colour": off, "audio_level": {}}}))
    extended = tmp_path / "extended"
    assert main(["map", "extend", "--config", str(config), "--state", str(learned),
                 "--attribute", "audio_level", "--to", str(extended)]) == 0  # fmt: skip
    with Store.open(store_path(extended), create=False, readonly=True) as store:
        dims = store.map_attributes()
    assert dims == ("audio_level", "room_colour.cos", "room_colour.sin", "time_of_drive")
    capsys.readouterr()
    assert main(["status", "--state", str(extended)]) == 0  # says where the history is
    assert f"the map was extended from {learned.resolve()}" in capsys.readouterr().out
    audio = {"audio_level": {"enabled": True}}
    _measure(extended, quick_config(attributes=audio), 1)  # room colour missing: runs
    _measure(extended, quick_config(attributes={**audio, **colour}), 1)  # all three: runs
    wider = {**audio, "time_of_drive": {"bounds": [0.0, 600.0]}}
    with pytest.raises(MapNormalisationError, match="time_of_drive"):
        _measure(extended, quick_config(attributes=wider), 1)


def _drop_builtin(monkeypatch, name):
    """The built-in ``name`` is not installed at all (no error: simply absent)."""
    from app import plugins

    real = plugins._builtin_candidates

    def without(builtins, *rest):
        return real([b for b in builtins if b[0] != name], *rest)

    monkeypatch.setattr(plugins, "_builtin_candidates", without)


def test_an_uninstalled_plugins_leftover_section_is_fine_while_the_map_has_its_attribute(
    tmp_path, monkeypatch
):
    from app.config import ConfigError
    from app.store import Store, store_path
    from app.testing import quick_config

    state = tmp_path / "state"
    with_audio = quick_config(attributes={"audio_level": {"enabled": True, "weight": 2.0}})
    _measure(state, with_audio, 1)
    _drop_builtin(monkeypatch, "audio_level")
    _measure(state, with_audio, 1)  # its section is left in the config: runs, audio missing
    with Store.open(store_path(state), create=False, readonly=True) as store:
        assert store.measurements()[-1].raw["audio_level"] is None
    with pytest.raises(ConfigError, match="no plugin provides an attribute 'audio_level'"):
        _measure(tmp_path / "fresh", with_audio, 1)  # no map of it: the section is a mistake


def test_a_robot_left_with_nothing_weighted_to_measure_is_told_the_real_reason(
    tmp_path, monkeypatch
):
    """Only audio_level has a weight in this map; with its plugin broken the robot would
    measure nothing the map can use. The refusal must say that, not 'enable an attribute'."""
    from app.config import ConfigError
    from app.testing import quick_config

    state = tmp_path / "state"
    only_audio = {"audio_level": {"enabled": True}, "time_of_drive": {"weight": 0.0}}
    _measure(state, quick_config(attributes=only_audio), 1)
    _break_audio_level(monkeypatch)
    with pytest.raises(ConfigError) as info:
        _measure(state, quick_config(attributes=only_audio), 1)
    text = str(info.value)
    assert "nothing with a weight is measured now" in text
    assert (
        "audio_level (no loaded plugin provides it" in text
        and "no attribute is enabled" not in text
    )


def test_a_sample_with_only_weightless_readings_is_measured_again_not_a_crash(tmp_path):
    """A weighted sampler that fails once leaves a sample the map's distance cannot use: the
    robot measures again, as for an all-missing sample (it used to end the run)."""
    from app.testing import open_runtime, quick_config

    config = quick_config(
        attributes={"audio_level": {"enabled": True}, "time_of_drive": {"weight": 0.0}}
    )
    rt = open_runtime(tmp_path, "explore", config=config, people=0)
    try:
        audio = next(a for a in rt.services.attributes if a.name == "audio_level")
        real_poll, failed = audio.sampler.poll, []

        def poll_failing_once():
            if not failed:
                failed.append(True)
                raise OSError("the microphone dropped out")
            return real_poll()

        audio.sampler.poll = poll_failing_once
        rt.run(until=lambda r: r.counts.measurements >= 1, seconds=600, handle_signals=False)
        (measurement,) = rt.memory.store.measurements()
    finally:
        rt.close()
    assert failed and measurement.raw["audio_level"] is not None


def test_a_plugin_upgrade_that_renames_dimensions_gets_the_fixes_that_work():
    from app.context_map import ContextMap
    from app.map_attributes import attribute_mismatch, extend_map

    mismatch = attribute_mismatch(("twod.a", "twod.b"), ("twod.x", "twod.y"))
    assert mismatch is not None and mismatch.changed == ("twod",)
    text = mismatch.message("S")
    assert "twod's dimensions changed" in text and "enabled = false" in text
    assert "map extend" not in text and "enable it again" not in text
    cm = ContextMap(rows=2, cols=2, n_attributes=2, attributes=("twod.a", "twod.b"), seed=1)
    with pytest.raises(ValueError, match=r"already has the attribute\(s\) \['twod'\]"):
        extend_map(cm, ("twod.x", "twod.y"), 1.0)


def test_a_learned_attributes_unit_changing_is_not_offered_a_bounds_fix(tmp_path):
    from app.map_attributes import MapNormalisationError, check_measured_like_before
    from app.testing import as_attribute

    class Loudness:
        name, unit, bounds, weight = "loudness", "sone", (0.0, 100.0), 1.0

        def start(self, robot, clock): ...
        def poll(self): ...
        def cancel(self): ...

    previous = {"loudness": {"plugin": "loud", "unit": "dB", "bounds": [[0.0, 100.0]]}}
    with pytest.raises(MapNormalisationError) as info:
        check_measured_like_before([as_attribute(Loudness())], previous, tmp_path)
    assert "go back to the plugin that measured it" in str(info.value)
    assert "bounds =" not in str(info.value)


def test_config_show_with_a_state_judges_a_leftover_section_as_a_run_there_would(
    tmp_path, monkeypatch, capsys
):
    from app.cli import main
    from app.config import to_toml
    from app.testing import quick_config

    state = tmp_path / "state"
    _measure(state, quick_config(attributes={"audio_level": {"enabled": True}}), 1)
    _drop_builtin(monkeypatch, "audio_level")
    config = tmp_path / "robot.toml"
    config.write_text(to_toml({"attributes": {"audio_level": {"weight": 1.0}}}))
    assert main(["config", "show", "--config", str(config), "--state", str(state)]) == 0
    monkeypatch.setenv("AFFECTA_STATE_DIR", str(state))  # as the service sets it
    assert main(["config", "show", "--config", str(config)]) == 0  # the store a run would use
    capsys.readouterr()
    assert main(["plugins", "--config", str(config)]) == 0  # listed, the section set aside
    assert "[attributes.audio_level]: no loaded plugin provides it" in capsys.readouterr().err
    fresh = ["config", "show", "--config", str(config), "--state", str(tmp_path / "fresh")]
    assert main(fresh) == 2  # no map of it there: the section is a mistake
    assert "no plugin provides an attribute 'audio_level'" in capsys.readouterr().err
    off = {"enabled": False}
    config.write_text(
        to_toml({"attributes": {"audio_level": {}, "time_of_drive": off, "room_colour": off}})
    )
    assert main(["config", "show", "--config", str(config)]) == 2  # as the run would refuse
    assert "nothing with a weight is measured now" in capsys.readouterr().err


def _target_in_the_way(tmp_path, kind):
    """A ``--to`` that cannot become a state directory, as ``kind`` says."""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    if kind == "a file":
        return blocker, "File exists"
    if kind == "under a file":
        return blocker / "sub", "Not a directory"
    if kind == "the old store itself":
        return tmp_path / "old" / DB_NAME, "File exists"
    if kind == "under /proc/self":
        return Path("/proc/self/x"), "No such file or directory"
    loop = tmp_path / "loop"
    loop.symlink_to(tmp_path / "back")
    (tmp_path / "back").symlink_to(loop)
    return loop, "Too many levels of symbolic links"


@pytest.mark.parametrize(
    "kind", ["a file", "under a file", "the old store itself", "under /proc/self", "a loop"]
)
def test_map_extend_into_a_directory_that_cannot_be_made_is_one_line_and_the_old_store_stays(
    tmp_path, capsys, kind
):
    from app.cli import main

    if kind == "under /proc/self" and not Path("/proc/self").is_dir():
        pytest.skip("no /proc here")
    cm = ContextMap(rows=3, cols=3, n_attributes=1, seed=1, attributes=("time_of_drive",))
    make_state(tmp_path / "old", cm)
    old_bytes = (tmp_path / "old" / DB_NAME).read_bytes()
    target, reason = _target_in_the_way(tmp_path, kind)
    config = tmp_path / "extend.toml"
    config.write_text("[attributes.audio_level]\nenabled = true\n")
    assert main(["map", "extend", "--config", str(config), "--state", str(tmp_path / "old"),
                 "--attribute", "audio_level", "--to", str(target)]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert err == f"affecta: {target}: cannot make the new state directory ({reason})\n"
    assert (tmp_path / "old" / DB_NAME).read_bytes() == old_bytes


def test_doctor_says_when_another_plugins_code_now_measures_a_learned_attribute(
    tmp_path, monkeypatch, capsys
):
    """Another distribution's plugin of the same name taking over an attribute (the first
    uninstalled) was one log line at start, and ``doctor`` said all was well."""
    import json
    import sqlite3

    from app.cli import main
    from app.config import Config
    from app.doctor import check_stored_map
    from app.store import store_path

    state = tmp_path / "state"
    assert main(["simulate", "--state", str(state), "--minutes", "2", "--seed", "1",
                 "--people", "0", "--mode", "explore", "--no-web", "--quiet"]) == 0  # fmt: skip
    capsys.readouterr()
    monkeypatch.setenv("AFFECTA_STATE_DIR", str(state))
    assert "warning" not in check_stored_map(Config()).detail
    db = sqlite3.connect(store_path(state))
    (text,) = db.execute("SELECT config FROM runs").fetchone()
    config = json.loads(text)
    config["measured"]["time_of_drive"]["code"] = "affecta_other.TimeOfDrive"
    db.execute("UPDATE runs SET config = ?", (json.dumps(config),))
    db.commit()
    db.close()
    check = check_stored_map(Config())
    assert check.ok
    assert (
        "warning: attribute time_of_drive was measured by plugin 'time_of_drive' "
        "(affecta_other.TimeOfDrive) when the map learned it, now by 'time_of_drive' "
        "(plugins.time_of_drive." in check.detail
    )
