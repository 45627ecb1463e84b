"""``affecta export``: a store's rows for a lab's statistics, checked against the store itself."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import sqlite3
import subprocess
import sys
from contextlib import closing
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
from fuzz_helpers import make_real_store

from app.cli import main
from app.clock import VirtualClock
from app.context_map import ContextMap
from app.store import Store, store_path

ROOT = Path(__file__).resolve().parent.parent
#: Participant codes and rooms a spreadsheet or a CSV reader could trip over.
AWKWARD = ["P,03", 'say "hi"', "two\nlines", "Zoë-李-🙂", "  padded  ", "semi;colon", "'quoted"]
#: ... and the ones a spreadsheet would run as a formula.
FORMULAS = ["=1+2", "+49 30", "-P03", "@SUM(A1)", '=HYPERLINK("http://x")']


def export(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(["export", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def csv_rows(text: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(text, newline="")))


def stored(path: Path, sql: str) -> list[tuple]:
    """The store's own rows, read with plain SQL (not through the export's code)."""
    with closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
        return db.execute(sql).fetchall()


def write_sql(path: Path, sql: str) -> None:
    """Change a store behind its back (damage it), as a person with ``sqlite3`` might."""
    with closing(sqlite3.connect(path)) as db:
        db.execute(sql)
        db.commit()


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> Path:
    """A state directory two quick simulations (two runs, two rooms) left."""
    state = tmp_path_factory.mktemp("sim") / "state"
    for seed, room, minutes in ((2, "2x3", "4"), (3, "6x5", "6")):
        argv = ["simulate", "--state", str(state), "--minutes", minutes, "--seed", str(seed),
                "--people", "2", "--room", room, "--no-web", "--quiet"]  # fmt: skip
        assert main(argv) == 0
    return state


def labelled_store(state: Path, people: list[str | None], rooms: list[str | None]) -> Path:
    """A store with one interaction per (participant, room) pair given, every third without
    a vote, in two runs of different modes; the readings include a missing one."""
    state.mkdir(parents=True, exist_ok=True)
    clock = VirtualClock(5.0)
    with Store.open(store_path(state)) as store:
        from app.memory import Memory

        for run_no, mode in enumerate(("train", "validate")):
            run = store.start_run(mode=mode, config={"run": run_no})
            memory = Memory.open(
                store,
                new_map_factory=lambda: ContextMap(
                    rows=3, cols=3, n_attributes=2, seed=1, attributes=["time_of_drive", "sound"]
                ),
                run_id=run,
                clock=clock,
                snapshot_every=10,
            )
            for i, (person, room) in enumerate(zip(people, rooms, strict=True)):
                sound = None if i % 4 == 1 else -40.0 - i
                x = np.array([0.1 * (i % 9), math.nan if sound is None else 0.5])
                node = memory.observe(
                    {"time_of_drive": 2.5 + i, "sound": sound}, x, learn=True, mode=mode, room=room
                )
                shown = (i % 4, (i + 2) % 4)
                winner = None if i % 3 == 2 else shown[i % 2]
                memory.record_interaction(
                    node, shown, winner, source="web", strategy="paper", person=person, room=room
                )
                clock.advance(7.0)
    return state


# --------------------------------------------------------------------------------------------
# The rows are the store's


def test_interactions_are_the_stores_rows_with_their_runs_mode(simulated, capsys):
    code, out, err = export(capsys, "--state", str(simulated))
    assert code == 0, err
    rows = csv_rows(out)
    expected = stored(
        store_path(simulated),
        "SELECT i.id, i.run_id, r.mode, i.person, i.room, i.node_row, i.node_col, "
        "i.shown_first, i.shown_second, i.winner, i.source, i.strategy, i.interrupted, i.wall "
        "FROM interactions i JOIN runs r ON r.id = i.run_id ORDER BY i.id",
    )
    assert len(expected) > 0 and len(rows) == len(expected)
    assert {r["run_id"] for r in rows} == {"1", "2"}  # (both runs: the join is per row)
    for row, want in zip(rows, expected, strict=True):
        got = (
            int(row["interaction_id"]),
            int(row["run_id"]),
            row["mode"],
            row["participant"] or None,
            row["room"] or None,
            int(row["node_row"]),
            int(row["node_col"]),
            int(row["shown_first"]),
            int(row["shown_second"]),
            None if row["winner"] == "" else int(row["winner"]),
            row["source"],
            row["strategy"],
            int(row["interrupted"]),
            float(row["wall_epoch"]),
        )
        assert got == want
        stamp = datetime.fromisoformat(row["wall_utc"])
        assert stamp.utcoffset().total_seconds() == 0 and row["wall_utc"].endswith("Z")
        assert abs(stamp.timestamp() - want[-1]) < 1e-5


def test_behaviours_are_named_as_the_run_showed_them(simulated, capsys):
    from app.experiment.report import behaviour_names

    names = behaviour_names()  # (the built-in table, which the simulations showed)
    _, out, _ = export(capsys, "--state", str(simulated))
    rows = csv_rows(out)
    for row in rows:
        assert row["shown_first_name"] == names[int(row["shown_first"])]
        assert row["shown_second_name"] == names[int(row["shown_second"])]
        if row["winner"]:
            assert row["winner_name"] == names[int(row["winner"])]
    assert len({r["shown_first_name"] for r in rows} | {r["shown_second_name"] for r in rows}) > 1


def test_a_run_s_own_table_names_its_behaviours_else_the_configs(tmp_path, capsys):
    from app.experiment.report import behaviour_names

    state = tmp_path / "state"
    state.mkdir()
    own = {"behavior_table": {"behaviors": [{"name": n} for n in ("zero", "one", "two", "three")]}}
    with Store.open(store_path(state)) as store:
        for config in (own, {}):  # (the second: a run from before tables were recorded)
            run = store.start_run(mode="train", config=config)
            with store.transaction():
                vote = store.add_vote_event((0, 0), 1, 3)
                store.add_interaction(run_id=run, wall=1e9, mono=1.0, node=(0, 0), shown=(3, 1),
                                      winner=1, source="sim", strategy="paper", person=None,
                                      room=None, event_seq=vote)  # fmt: skip
    _, out, _ = export(capsys, "--state", str(state))
    first, second = csv_rows(out)
    assert (first["shown_first_name"], first["shown_second_name"]) == ("three", "one")
    assert first["winner_name"] == "one"
    config = behaviour_names()
    assert (second["shown_first_name"], second["winner_name"]) == (config[3], config[1])


def test_no_vote_rows_have_an_empty_winner(tmp_path, capsys):
    path = make_real_store(tmp_path / "affecta.db")
    none = stored(path, "SELECT id FROM interactions WHERE winner IS NULL ORDER BY id")
    assert none  # (the fixture has some)
    code, out, err = export(capsys, "--state", str(tmp_path))
    assert code == 0, err
    rows = csv_rows(out)
    assert [int(r["interaction_id"]) for r in rows if r["winner"] == ""] == [i for (i,) in none]
    assert all(r["winner_name"] == "" for r in rows if r["winner"] == "")
    assert all(r["winner"] in (r["shown_first"], r["shown_second"]) for r in rows if r["winner"])
    _, out, _ = export(capsys, "--state", str(tmp_path), "--format", "jsonl")
    records = [json.loads(line) for line in out.splitlines()]
    assert [r["interaction_id"] for r in records if r["winner"] is None] == [i for (i,) in none]


def test_runs_are_the_stores(simulated, capsys):
    code, out, err = export(capsys, "--state", str(simulated), "--what", "runs")
    assert code == 0, err
    expected = stored(
        store_path(simulated), "SELECT id, started_wall, mode, app_version FROM runs ORDER BY id"
    )
    got = [
        (int(r["run_id"]), float(r["started_epoch"]), r["mode"], r["app_version"])
        for r in csv_rows(out)
    ]
    assert got == expected and len(got) == 2


def test_measurements_have_one_column_per_dimension_empty_when_missing(tmp_path, capsys):
    path = make_real_store(tmp_path / "affecta.db")
    (attributes,) = stored(path, "SELECT attributes FROM snapshots ORDER BY id DESC LIMIT 1")[0]
    dims = json.loads(attributes)
    code, out, err = export(capsys, "--state", str(tmp_path), "--what", "measurements")
    assert code == 0, err
    rows = csv_rows(out)
    header = next(csv.reader(io.StringIO(out)))
    assert header[-len(dims) :] == [f"raw_{d}" for d in dims]
    expected = stored(
        path, "SELECT id, run_id, mode, room, node_row, node_col, learned, raw FROM measurements"
    )
    assert len(rows) == len(expected)
    missing = 0
    for row, (mid, run, mode, room, r, c, learned, raw) in zip(rows, expected, strict=True):
        assert (int(row["measurement_id"]), int(row["run_id"]), row["mode"]) == (mid, run, mode)
        assert (row["room"], int(row["node_row"]), int(row["node_col"])) == (room, r, c)
        assert int(row["learned"]) == learned
        for d, value in json.loads(raw).items():
            cell = row[f"raw_{d}"]
            missing += value is None
            assert (cell == "") if value is None else (float(cell) == value)
    assert missing > 0  # (the fixture lacks some readings: empty cells were checked)


# --------------------------------------------------------------------------------------------
# CSV a reader and a spreadsheet can take


def test_awkward_participants_and_rooms_round_trip_through_csv(tmp_path, capsys):
    people = [*AWKWARD, None]
    rooms = [*reversed(AWKWARD), None]
    state = labelled_store(tmp_path / "state", people, rooms)
    code, out, err = export(capsys, "--state", str(state))
    assert code == 0, err
    rows = list(csv.reader(io.StringIO(out, newline="")))
    header, body = rows[0], rows[1:]
    assert len(body) == 2 * len(people)
    assert all(len(r) == len(header) for r in body)  # (no comma or newline split a row)
    p, room = header.index("participant"), header.index("room")
    assert [r[p] for r in body] == [x or "" for x in people] * 2
    assert [r[room] for r in body] == [x or "" for x in rooms] * 2
    modes = [r[header.index("mode")] for r in body]
    assert modes == ["train"] * len(people) + ["validate"] * len(people)


def test_formula_like_text_is_neutralised_in_csv_but_not_numbers(tmp_path, capsys):
    state = labelled_store(tmp_path / "state", FORMULAS, list(reversed(FORMULAS)))
    _, out, _ = export(capsys, "--state", str(state))
    rows = csv_rows(out)
    assert [r["participant"] for r in rows] == ["'" + x for x in FORMULAS] * 2
    assert [r["room"] for r in rows] == ["'" + x for x in reversed(FORMULAS)] * 2
    _, out, _ = export(capsys, "--state", str(state), "--what", "measurements")
    measured = csv_rows(out)
    sounds = [r["raw_sound"] for r in measured if r["raw_sound"]]
    assert sounds and all(s.startswith("-") and float(s) < 0 for s in sounds)  # numbers as is
    assert all(r["room"].startswith("'") for r in measured)
    _, out, _ = export(capsys, "--state", str(state), "--format", "jsonl")
    assert [json.loads(line)["participant"] for line in out.splitlines()] == FORMULAS * 2


def test_jsonl_is_one_object_a_line_with_values_as_stored(tmp_path, capsys):
    people = [*AWKWARD, *FORMULAS, None]
    state = labelled_store(tmp_path / "state", people, people)
    code, out, err = export(capsys, "--state", str(state), "--format", "jsonl")
    assert code == 0, err
    records = [json.loads(line) for line in out.splitlines()]
    expected = stored(
        store_path(state),
        "SELECT i.id, r.mode, i.person, i.room, i.winner, i.mono FROM interactions i "
        "JOIN runs r ON r.id = i.run_id ORDER BY i.id",
    )
    got = [
        (r["interaction_id"], r["mode"], r["participant"], r["room"], r["winner"], r["run_clock_s"])
        for r in records
    ]
    assert got == expected
    _, out, _ = export(capsys, "--state", str(state), "--what", "measurements", "--format", "jsonl")
    measured = [json.loads(line) for line in out.splitlines()]
    assert any(m["raw_sound"] is None for m in measured)
    assert all(isinstance(m["learned"], bool) for m in measured)


def test_an_empty_store_exports_the_header_only(tmp_path, capsys):
    (tmp_path / "state").mkdir()
    Store.open(store_path(tmp_path / "state")).close()
    for what in ("interactions", "runs", "measurements"):
        code, out, err = export(capsys, "--state", str(tmp_path / "state"), "--what", what)
        assert code == 0, err
        assert len(list(csv.reader(io.StringIO(out)))) == 1
        code, out, _ = export(capsys, "--state", str(tmp_path / "state"), "--what", what,
                              "--format", "jsonl")  # fmt: skip
        assert code == 0 and out == ""


# --------------------------------------------------------------------------------------------
# One moment of a store a robot writes


def test_the_export_reads_one_moment_while_a_robot_writes(tmp_path, capsys, monkeypatch):
    """A run and its interaction written between the export's reads of runs and interactions
    are in neither: without the snapshot the interaction came with no mode."""
    state = labelled_store(tmp_path / "state", ["P01", "P02", "P03"], ["a", "b", "c"])
    before = stored(store_path(state), "SELECT COUNT(*) FROM interactions")[0][0]
    real_runs = Store.runs

    def runs_then_a_robot_writes(self):
        out = real_runs(self)
        if self.readonly:
            with Store.open(store_path(state)) as writer:
                run = writer.start_run(mode="train", config={})
                with writer.transaction():
                    writer.add_interaction(run_id=run, wall=2e9, mono=0.0, node=(0, 0),
                                           shown=(0, 1), winner=None, source="sim",
                                           strategy="paper", person="late", room=None,
                                           event_seq=None)  # fmt: skip
        return out

    monkeypatch.setattr(Store, "runs", runs_then_a_robot_writes)
    code, out, err = export(capsys, "--state", str(state))
    assert code == 0, err
    rows = csv_rows(out)
    assert len(rows) == before and all(r["mode"] for r in rows)
    assert stored(store_path(state), "SELECT COUNT(*) FROM interactions")[0][0] == before + 1
    monkeypatch.undo()
    _, out, _ = export(capsys, "--state", str(state))  # (and the next export has it)
    assert [r["participant"] for r in csv_rows(out)][-1] == "late"


# --------------------------------------------------------------------------------------------
# --out, and what is refused


def test_out_writes_the_same_bytes_as_stdout(simulated, tmp_path, capsys):
    _, out, _ = export(capsys, "--state", str(simulated))
    target = tmp_path / "votes.csv"
    code, printed, err = export(capsys, "--state", str(simulated), "--out", str(target))
    assert code == 0 and printed == "", err
    assert target.read_bytes() == out.encode("utf-8")
    assert f"{len(csv_rows(out))} interactions" in err
    assert [p.name for p in tmp_path.iterdir()] == ["votes.csv"]  # (no temporary file left)


@pytest.mark.parametrize("failing", ["fsync", "replace"])
def test_a_failed_write_leaves_the_earlier_file_intact(tmp_path, capsys, monkeypatch, failing):
    state = labelled_store(tmp_path / "state", ["P01", "P02"], ["a", "b"])
    target = tmp_path / "out" / "votes.csv"
    target.parent.mkdir()
    assert export(capsys, "--state", str(state), "--out", str(target))[0] == 0
    earlier = target.read_bytes()
    labelled_store(state, ["P03"], ["c"])  # (more rows: a new export would differ)

    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(f"app.commands.export.os.{failing}", full)
    code, _, err = export(capsys, "--state", str(state), "--out", str(target))
    assert code == 2
    assert err.startswith(f"affecta: {target}: cannot write the export: No space left")
    assert len(err.strip().splitlines()) == 1
    assert target.read_bytes() == earlier
    assert [p.name for p in target.parent.iterdir()] == ["votes.csv"]
    monkeypatch.undo()
    assert export(capsys, "--state", str(state), "--out", str(target))[0] == 0
    assert target.read_bytes() != earlier and b"P03" in target.read_bytes()


def test_an_unwritable_out_is_one_line(tmp_path, capsys, monkeypatch):
    state = labelled_store(tmp_path / "state", ["P01"], ["a"])

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr("app.commands.export.tempfile.mkstemp", denied)
    code, out, err = export(capsys, "--state", str(state), "--out", str(tmp_path / "x.csv"))
    assert code == 2 and out == ""
    assert err == f"affecta: {tmp_path / 'x.csv'}: cannot write the export: Permission denied\n"
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes a read-only directory anyway")
def test_a_read_only_directory_is_refused_in_one_line(tmp_path, capsys):
    state = labelled_store(tmp_path / "state", ["P01"], ["a"])
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        code, _, err = export(capsys, "--state", str(state), "--out", str(locked / "x.csv"))
    finally:
        locked.chmod(0o700)
    assert code == 2 and "cannot write the export" in err and list(locked.iterdir()) == []


def test_bad_places_to_write_are_refused_before_the_store_is_read(tmp_path, capsys):
    state = labelled_store(tmp_path / "state", ["P01"], ["a"])
    db = store_path(state)
    before = db.read_bytes()
    (tmp_path / "a-file").write_text("x")
    cases = {
        str(tmp_path): "is a directory",
        str(tmp_path / "missing" / "x.csv"): "no directory",
        str(tmp_path / "a-file" / "x.csv"): "no directory",
        str(db): "is the store itself",
        str(state / ".." / "state" / "affecta.db"): "is the store itself",
        "/dev/null": "not a regular file",
    }
    for out, said in cases.items():
        code, printed, err = export(capsys, "--state", str(state), "--out", out)
        assert code == 2 and printed == "", out
        assert err.startswith("affecta: ") and said in err and len(err.splitlines()) == 1, err
    assert db.read_bytes() == before


def test_no_store_and_a_damaged_store_are_one_line_and_exit_2(tmp_path, capsys):
    code, out, err = export(capsys, "--state", str(tmp_path / "nothing"))
    assert code == 2 and out == "" and "no store here" in err and len(err.splitlines()) == 1
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "affecta.db").write_bytes(b"SQLite format 3\x00" + b"\x01" * 300)
    code, out, err = export(capsys, "--state", str(damaged))
    assert code == 2 and out == "" and err.startswith("affecta: ") and len(err.splitlines()) == 1
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    write_sql(foreign / "affecta.db", "CREATE TABLE t (x)")
    code, _, err = export(capsys, "--state", str(foreign))
    assert code == 2 and "not an affecta store" in err


def test_a_damaged_row_is_one_line_naming_the_store(tmp_path, capsys):
    state = labelled_store(tmp_path / "state", ["P01", "P02"], ["a", "b"])
    write_sql(store_path(state), "UPDATE interactions SET wall = 1e300 WHERE id = 2")
    code, out, err = export(capsys, "--state", str(state))
    assert code == 2 and out == ""
    assert err.startswith(f"affecta: {store_path(state)}: damaged: interaction 2 ")
    assert len(err.splitlines()) == 1


@pytest.mark.parametrize(
    "argv",
    [["--what", "votes"], ["--format", "xlsx"], ["--out", ""], ["--out", " "]],
)
def test_bad_arguments_are_usage_errors(argv, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["export", *argv])
    assert stop.value.code == 2
    assert capsys.readouterr().err.startswith("usage: affecta export ")


def test_export_loads_none_of_the_heavy_modules(simulated, tmp_path):
    """(The behaviour names come from the runs' records or the config's table, not from the
    report's module, which imports matplotlib: an export on a Raspberry Pi is not a figure.)"""
    heavy = ("py_trees", "pluggy", "cv2", "matplotlib", "serial", "app.runtime", "trees.factory")
    (tmp_path / "older").mkdir()
    older = make_real_store(tmp_path / "older" / "affecta.db").parent  # (runs without a table)
    exports = [
        ["export", "--state", str(state), "--out", str(tmp_path / f"{n}.csv"), "--what", what]
        for n, state in enumerate((simulated, older))
        for what in ("interactions", "measurements")
    ]
    code = (
        "import sys, json\n"
        "from app.cli import main\n"
        f"assert all(main(argv) == 0 for argv in {exports!r})\n"
        f"print(json.dumps([m for m in {list(heavy)!r} if m in sys.modules]))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
        env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)},
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1]) == []
    assert (tmp_path / "0.csv").stat().st_size > 0 and (tmp_path / "1.csv").stat().st_size > 0
