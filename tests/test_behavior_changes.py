"""A store's votes stay with the behaviours they were given for.

Votes are kept by intensity: a vote for 2 says people preferred what 2 showed then. A table
edited between runs (a faster 2, another song) would have the next votes for 2 count with
the old ones, and nothing in the store said so. Each run now records what its table shows
(a digest per behaviour), and a run that would go on from stored votes with other shows is
refused unless the researcher accepts it.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

import pytest

from app.behavior_table import (
    BehaviorsChangedError,
    behaviors_changed,
    load_behavior_table,
)
from app.cli import main
from app.store import Store, store_path


def _builtin_text() -> str:
    return (importlib.resources.files("app.data") / "behaviors.toml").read_text("utf-8")


def _table_file(folder: Path, old: str = "", new: str = "") -> Path:
    """A copy of the built-in table, with ``old`` replaced by ``new`` once."""
    text = _builtin_text()
    if old:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path = folder / "behaviors.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _config(folder: Path, table: Path) -> Path:
    """A quick simulation's config (time of drive only, short waits) naming ``table``."""
    path = folder / "affecta.toml"
    path.write_text(
        f'[tree]\nbehaviors_file = "{table}"\nperson_timeout_s = 20.0\nvote_timeout_s = 15.0\n'
        "[attributes.audio_level]\nenabled = false\n"
        "[attributes.room_colour]\nenabled = false\n",
        encoding="utf-8",
    )
    return path


def _simulate(config: Path, state: Path, *extra: str) -> int:
    return main(["simulate", "--config", str(config), "--state", str(state), "--minutes", "6",
                 "--seed", "3", "--people", "2", "--room", "2x3", "--no-web", "--quiet",
                 *extra])  # fmt: skip


def _runs(state: Path) -> int:
    with Store.open(store_path(state), create=False, readonly=True) as store:
        return store.totals().runs


def test_a_copy_or_a_rename_is_the_same_table_and_an_edit_changes_only_its_behaviour(tmp_path):
    builtin = load_behavior_table(None)
    record = builtin.record()
    (tmp_path / "copy").mkdir()
    copy = load_behavior_table(_table_file(tmp_path / "copy"))
    assert behaviors_changed(copy, record) == []  # (another file, the same shows)
    (tmp_path / "renamed").mkdir()
    renamed = load_behavior_table(_table_file(tmp_path / "renamed", '"lively"', '"brisk"'))
    assert behaviors_changed(renamed, record) == []  # (a name is not what people see)
    (tmp_path / "faster").mkdir()
    faster = load_behavior_table(
        _table_file(tmp_path / "faster", "speed_mm_s = 180", "speed_mm_s = 200")
    )
    assert behaviors_changed(faster, record) == [faster.label(2)]
    both = tmp_path / "both.toml"
    both.write_text(
        _builtin_text()
        .replace('name = "lively"', 'name = "brisk"')
        .replace("speed_mm_s = 180", "speed_mm_s = 200"),
        encoding="utf-8",
    )
    assert behaviors_changed(load_behavior_table(both), record) == ["2 brisk (then 'lively')"]


def test_a_change_of_the_shared_pattern_changes_every_behaviour_that_moves(tmp_path):
    """Intensity 0 stands still whatever the pattern says: its shows are unchanged."""
    builtin = load_behavior_table(None)
    first = builtin.pattern[0]
    text = _builtin_text()
    size = f"size = {first.size:g}"
    assert size in text
    path = tmp_path / "behaviors.toml"
    path.write_text(text.replace(size, f"size = {first.size + 10:g}", 1), encoding="utf-8")
    edited = load_behavior_table(path)
    assert edited.pattern[0].size == first.size + 10
    moving = [builtin.label(b.intensity) for b in builtin.behaviors if b.moves]
    assert moving and builtin.label(0) not in moving
    assert behaviors_changed(edited, builtin.record()) == moving


def test_a_store_without_a_recorded_table_has_nothing_to_compare_with():
    table = load_behavior_table(None)
    assert behaviors_changed(table, None) == []
    assert behaviors_changed(table, {"source": "x"}) == []


def test_votes_given_under_one_table_are_not_mixed_with_another_s_without_a_word(tmp_path, capsys):
    """The researcher tunes behaviour 2 between two study sessions: the second session is
    refused before anything is recorded, with what changed and the ways on; accepted, it
    runs and records its table, so the session after it is compared with that."""
    (tmp_path / "first").mkdir()
    (tmp_path / "second").mkdir()
    first = _config(tmp_path / "first", _table_file(tmp_path / "first"))
    state = tmp_path / "state"
    assert _simulate(first, state) == 0
    capsys.readouterr()
    with Store.open(store_path(state), create=False, readonly=True) as store:
        votes = store.totals().votes
        recorded = store.latest_behavior_table()
    assert votes > 0, "the first session gave no vote to go on from"
    assert recorded == load_behavior_table(tmp_path / "first" / "behaviors.toml").record()

    tuned = _table_file(tmp_path / "second", "speed_mm_s = 180", "speed_mm_s = 200")
    second = _config(tmp_path / "second", tuned)
    assert _simulate(second, state) == 2
    err = capsys.readouterr().err
    assert f"the store's {votes} votes were given for other behaviours" in err
    assert "2 lively" in err and "--accept-changed-behaviors" in err
    assert "1 gentle" not in err and "3 exuberant" not in err
    assert _runs(state) == 1  # (refused before its run was recorded)

    assert _simulate(second, state, "--accept-changed-behaviors") == 0
    capsys.readouterr()
    assert _runs(state) == 2
    assert _simulate(second, state) == 0  # (compared with the accepted table now)
    assert _simulate(first, state) == 2  # (and going back is a change again)
    # the report says that its counts pool the two tables' votes
    assert main(["report", "--state", str(state), "--out", str(tmp_path / "report")]) == 0
    text = (tmp_path / "report" / "report.md").read_text()
    assert "The votes were given under 2 behaviour tables" in text
    assert f"from run 2 ({tuned}) 2 lively showed otherwise" in text


def test_a_table_change_before_any_vote_mixes_nothing_and_is_not_refused(tmp_path):
    (tmp_path / "first").mkdir()
    (tmp_path / "second").mkdir()
    state = tmp_path / "state"
    first = _config(tmp_path / "first", _table_file(tmp_path / "first"))
    assert main(["simulate", "--config", str(first), "--state", str(state), "--minutes", "2",
                 "--seed", "3", "--people", "0", "--mode", "explore", "--no-web",
                 "--quiet"]) == 0  # fmt: skip
    tuned = _table_file(tmp_path / "second", "speed_mm_s = 180", "speed_mm_s = 200")
    assert _simulate(_config(tmp_path / "second", tuned), state) == 0


def test_doctor_says_what_run_would_refuse(tmp_path, monkeypatch):
    from app.config import load_config
    from app.doctor import check_behavior_table

    (tmp_path / "first").mkdir()
    (tmp_path / "second").mkdir()
    state = tmp_path / "state"
    first = _config(tmp_path / "first", _table_file(tmp_path / "first"))
    assert _simulate(first, state) == 0
    monkeypatch.setenv("AFFECTA_STATE_DIR", str(state))
    assert check_behavior_table(load_config(first)).ok
    tuned = _table_file(tmp_path / "second", "speed_mm_s = 280", "speed_mm_s = 300")
    check = check_behavior_table(load_config(_config(tmp_path / "second", tuned)))
    assert not check.ok and "3 exuberant" in check.detail
    with pytest.raises(BehaviorsChangedError):
        from app.behavior_table import check_behaviors_like_before

        with Store.open(store_path(state), create=False, readonly=True) as store:
            check_behaviors_like_before(
                load_behavior_table(tuned),
                store.latest_behavior_table(),
                store.totals().votes,
                accept=False,
            )


def test_a_map_extended_into_a_new_directory_keeps_its_votes_behaviours(tmp_path, capsys):
    """``map extend`` copies the map, votes and all, into a store with no interactions: a
    changed table there went on unrefused, the old votes mixing with the new shows."""
    (tmp_path / "first").mkdir()
    (tmp_path / "second").mkdir()
    first = _config(tmp_path / "first", _table_file(tmp_path / "first"))
    old, new = tmp_path / "old", tmp_path / "new"
    assert _simulate(first, old) == 0
    with_audio = tmp_path / "first" / "audio.toml"
    with_audio.write_text(first.read_text().replace(
        "[attributes.audio_level]\nenabled = false\n", ""), encoding="utf-8")  # fmt: skip
    assert main(["map", "extend", "--config", str(with_audio), "--state", str(old),
                 "--attribute", "audio_level", "--to", str(new), "--fill", "0.5"]) == 0  # fmt: skip
    capsys.readouterr()
    tuned = _table_file(tmp_path / "second", "speed_mm_s = 180", "speed_mm_s = 200")
    second = _config(tmp_path / "second", tuned)
    second.write_text(second.read_text().replace(
        "[attributes.audio_level]\nenabled = false\n", ""), encoding="utf-8")  # fmt: skip
    assert _simulate(second, new) == 2
    err = capsys.readouterr().err
    assert "votes were given for other behaviours" in err and "2 lively" in err
    with Store.open(store_path(old), create=False, readonly=True) as store:
        assert f"the store's {store.totals().votes} votes" in err


def test_exploring_with_another_table_is_not_refused_and_keeps_the_votes_table(tmp_path):
    """Exploring shows no behaviour, so it mixes no vote; but it must not record its own
    table either, or the next training run would be compared with that and let through."""
    (tmp_path / "first").mkdir()
    (tmp_path / "second").mkdir()
    state = tmp_path / "state"
    first = _config(tmp_path / "first", _table_file(tmp_path / "first"))
    assert _simulate(first, state) == 0
    tuned = _table_file(tmp_path / "second", "speed_mm_s = 180", "speed_mm_s = 200")
    second = _config(tmp_path / "second", tuned)
    assert _simulate(second, state, "--mode", "explore") == 0
    assert _simulate(second, state) == 2  # (training with it is still a change)
