"""``affecta plugins`` and ``affecta map extend``, run through the real CLI entry point."""

from __future__ import annotations

import json
import textwrap

import pytest

from app.cli import main
from app.clock import VirtualClock
from app.config import load_config
from app.map_attributes import check_stored_map, new_map_factory
from app.memory import Memory
from app.plugins import load_plugins
from app.store import DB_NAME, Store

BUILTINS = {"time_of_drive", "audio_level", "room_colour"}


def write_config(tmp_path, text):
    path = tmp_path / "robot.toml"
    path.write_text(textwrap.dedent(text))
    return str(path)


def test_plugins_lists_every_builtin_with_its_attributes(capsys):
    assert main(["plugins"]) == 0
    out = capsys.readouterr().out
    assert "time_of_drive 0.1.0 (built-in: plugins.time_of_drive)" in out
    assert "  time_of_drive: unit s, bounds [0, 30], weight 1, enabled" in out
    assert "  audio_level: unit dBFS, bounds [-80, -20], weight 1, enabled" in out
    assert "dimensions room_colour.cos, room_colour.sin" in out


def test_plugins_json_has_the_documented_fields_and_follows_the_config(tmp_path, capsys):
    config = write_config(
        tmp_path,
        """
        [attributes.audio_level]
        enabled = false
        [attributes.time_of_drive]
        weight = 2.5
        bounds = [1.0, 20.0]
        """,
    )
    assert main(["plugins", "--json", "--config", config]) == 0
    data = json.loads(capsys.readouterr().out)
    assert isinstance(data, list)
    assert {p["name"] for p in data} == BUILTINS
    for plugin in data:
        assert {"name", "version", "source", "attributes"} <= set(plugin)
        assert plugin["source"] == "built-in" and plugin["version"] == "0.1.0"
        for attribute in plugin["attributes"]:
            assert {"name", "unit", "bounds", "weight", "enabled"} <= set(attribute)
    attrs = {a["name"]: a for p in data for a in p["attributes"]}
    assert attrs["time_of_drive"]["weight"] == 2.5
    assert attrs["time_of_drive"]["bounds"] == [1.0, 20.0]
    assert attrs["audio_level"]["enabled"] is False
    assert attrs["room_colour"]["enabled"] is True
    assert attrs["room_colour"]["bounds"] == [-1.0, 1.0]
    assert attrs["room_colour"]["dimensions"] == ["room_colour.cos", "room_colour.sin"]


def test_a_config_naming_an_unknown_attribute_is_a_config_error(tmp_path, capsys):
    config = write_config(tmp_path, "[attributes.ceiling_height]\nweight = 1.0\n")
    assert main(["plugins", "--config", config]) == 2
    err = capsys.readouterr().err
    assert err.strip() == (
        f"affecta: config error: {config}: attributes.ceiling_height: no plugin provides an "
        "attribute 'ceiling_height'; available: audio_level, room_colour, time_of_drive"
    )


def test_a_broken_external_plugin_is_listed_with_its_error(tmp_path, monkeypatch, capsys):
    site = tmp_path / "site"
    info = site / "affecta_bad-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: affecta-bad\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[affecta]\nbad = affecta_bad\n")
    (site / "affecta_bad.py").write_text("import no_such_dependency\n")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("AFFECTA_DISABLE_PLUGIN_AUTOLOAD", "0")
    assert main(["plugins", "--json"]) == 1  # listed, and said by the exit status
    data = {p["name"]: p for p in json.loads(capsys.readouterr().out)}
    assert data["bad"]["loaded"] is False and data["bad"]["source"] == "affecta-bad"
    assert "No module named 'no_such_dependency'" in data["bad"]["errors"][0]
    assert set(data) >= BUILTINS  # the rest still load


def start_state(state, config_path):
    """A state dir whose map was learned with the config at ``config_path``."""
    config = load_config(config_path)
    plugins = load_plugins(config)
    state.mkdir(parents=True)
    store = Store.open(state / DB_NAME)
    run = store.start_run(mode="sim", config={})
    memory = Memory.open(
        store, new_map_factory=new_map_factory(config, plugins), run_id=run, clock=VirtualClock()
    )
    memory.record_interaction((2, 3), (1, 2), 2, source="sim", strategy="paper")
    memory.close()


def _resume_extended(store, state, config, plugins):
    """The extended store resumed as the next run would: its map checked against the
    config's attributes (a mismatch raises), then opened as the run's memory."""
    check_stored_map(store, plugins, state)
    run = store.start_run(mode="sim", config={})
    return Memory.open(
        store,
        new_map_factory=new_map_factory(config, plugins),
        run_id=run,
        clock=VirtualClock(),
    )


def test_map_extend_adds_a_newly_enabled_attribute_into_a_new_state_dir(tmp_path, capsys):
    before = write_config(
        tmp_path,
        """
        [map]
        seed = 1
        [attributes.audio_level]
        enabled = false
        [attributes.room_colour]
        enabled = false
        """,
    )
    start_state(tmp_path / "old", before)
    after = tmp_path / "after.toml"
    after.write_text("[map]\nseed = 1\n[attributes.room_colour]\nenabled = false\n")
    config = load_config(after)
    plugins = load_plugins(config)
    # with the new config the old map is refused, with the command to run
    with Store.open(tmp_path / "old" / DB_NAME, readonly=True, create=False) as store:
        try:
            check_stored_map(store, plugins, tmp_path / "old")
        except ValueError as exc:
            advice = str(exc)
    assert f"affecta map extend --state {tmp_path / 'old'} --attribute audio_level" in advice

    argv = ["map", "extend", "--state", str(tmp_path / "old"), "--attribute", "audio_level"]
    argv += ["--to", str(tmp_path / "new"), "--config", str(after), "--fill", "0.5"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "now audio_level, time_of_drive" in out
    with Store.open(tmp_path / "new" / DB_NAME) as store:
        memory = _resume_extended(store, tmp_path / "new", config, plugins)
        assert memory.map.best_behavior((2, 3)) == 2  # the vote survived the extension
        assert (memory.map.vectors[:, :, 0] == 0.5).all()
        memory.close()


def test_map_extend_adds_two_new_attributes_at_once_as_the_refusal_says(tmp_path, capsys):
    """Two attributes new since the map learned: the advice is one command with both (each
    alone would give a directory that still lacks the other), and that command works."""
    before = write_config(
        tmp_path,
        "[map]\nseed = 1\n[attributes.audio_level]\nenabled = false\n"
        "[attributes.room_colour]\nenabled = false\n",
    )
    start_state(tmp_path / "old", before)
    after = tmp_path / "after.toml"
    after.write_text("[map]\nseed = 1\n")
    config = load_config(after)
    plugins = load_plugins(config)
    with (
        Store.open(tmp_path / "old" / DB_NAME, readonly=True, create=False) as store,
        pytest.raises(ValueError) as refused,
    ):
        check_stored_map(store, plugins, tmp_path / "old")
    both = "--attribute audio_level --attribute room_colour"
    assert f"affecta map extend --state {tmp_path / 'old'} {both} --to NEWDIR" in str(refused.value)

    argv = ["map", "extend", "--state", str(tmp_path / "old"), *both.split()]
    argv += ["--to", str(tmp_path / "new"), "--config", str(after), "--seed", "3"]
    assert main(argv) == 0
    assert "with audio_level, room_colour" in capsys.readouterr().out
    with Store.open(tmp_path / "new" / DB_NAME) as store:
        memory = _resume_extended(store, tmp_path / "new", config, plugins)
        assert memory.map.attributes == plugins.dimensions
        assert memory.map.best_behavior((2, 3)) == 2  # the vote survived the extension
        memory.close()


def test_map_extend_refuses_unknown_and_disabled_attributes(tmp_path, capsys):
    argv = ["map", "extend", "--state", str(tmp_path), "--to", str(tmp_path / "n")]
    assert main([*argv, "--attribute", "ceiling"]) == 2
    assert "no plugin provides an attribute 'ceiling'; available: audio_level" in (
        capsys.readouterr().err
    )
    config = write_config(tmp_path, "[attributes.audio_level]\nenabled = false\n")
    assert main([*argv, "--attribute", "audio_level", "--config", config]) == 2
    assert "audio_level is disabled in the config" in capsys.readouterr().err
    assert main([*argv, "--attribute", "audio_level"]) == 2
    assert "no store in" in capsys.readouterr().err


def test_map_extend_names_the_plugin_that_may_provide_a_missing_attribute(
    tmp_path, capsys, monkeypatch
):
    """An attribute whose plugin failed to load, or is disabled, was "no plugin provides"
    alone, as if nothing were installed; a run's refusal names such plugins."""
    from app.plugins import DISABLE_PLUGINS_ENV

    argv = ["map", "extend", "--state", str(tmp_path), "--to", str(tmp_path / "n")]
    monkeypatch.setenv(DISABLE_PLUGINS_ENV, "audio_level")
    assert main([*argv, "--attribute", "audio_level"]) == 2
    err = capsys.readouterr().err
    assert "no plugin provides an attribute 'audio_level'" in err
    assert f"(disabled by ${DISABLE_PLUGINS_ENV}: audio_level)" in err
