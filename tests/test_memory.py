"""The journaled map: journal first, then apply; the map can always be rebuilt from the log."""

from __future__ import annotations

import math
import os
import sqlite3
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from app.clock import VirtualClock
from app.context_map import ContextMap
from app.memory import MapMismatchError, Memory
from app.store import DB_NAME, Store, StoreError

ATTRS = ("tod", "sound", "colour")
REPO = Path(__file__).resolve().parents[1]


def factory(**overrides: object) -> Callable[[], ContextMap]:
    kwargs: dict[str, object] = {"n_attributes": 3, "seed": 7, "attributes": ATTRS}
    kwargs.update(overrides)
    return lambda: ContextMap(**kwargs)  # type: ignore[arg-type]


def open_memory(path: Path, snapshot_every: int = 50, **overrides: object) -> Memory:
    store = Store.open(path)
    run = store.start_run(mode="sim", config={})
    return Memory.open(
        store,
        new_map_factory=factory(**overrides),
        run_id=run,
        clock=VirtualClock(),
        snapshot_every=snapshot_every,
    )


def raw_for(x: np.ndarray) -> dict[str, float | None]:
    return {name: None if math.isnan(v) else float(v) for name, v in zip(ATTRS, x, strict=True)}


def random_session(memory: Memory, steps: int, seed: int) -> None:
    """Random measurements (some with missing attributes, some not learned) and votes."""
    rng = np.random.default_rng(seed)
    for i in range(steps):
        x = rng.random(3)
        if i % 6 == 0:
            x[rng.integers(3)] = math.nan
        node = memory.observe(raw_for(x), x, learn=i % 4 != 3, mode="sim", room="big")
        a, b = (int(v) for v in rng.choice(4, size=2, replace=False))
        winner = None if i % 5 == 0 else (a if rng.random() < 0.5 else b)
        memory.record_interaction(node, (a, b), winner, source="sim", strategy="uniform")


def test_new_store_starts_from_the_factory_map(tmp_path):
    with open_memory(tmp_path / DB_NAME) as memory:
        assert memory.map == factory()()
        assert memory.store.has_map()
        assert memory.store.rebuild_map() == memory.map


def test_rebuild_equals_live_map_after_hundreds_of_updates_and_votes(tmp_path):
    with open_memory(tmp_path / DB_NAME, snapshot_every=37) as memory:
        random_session(memory, 300, seed=1)
        store = memory.store
        assert store.rebuild_map() == memory.map
        assert store.latest_map() == memory.map
        totals = store.totals()
        assert totals.measurements == 300 and totals.learned_measurements == 225
        assert totals.interactions == 300 and totals.votes == 240
        assert totals.events == 225 + 240
        # a snapshot every 37 events, of which the store keeps the initial and the newest
        assert totals.snapshots == 2
        assert store.events_since_snapshot() == (225 + 240) % 37
        assert memory.map != factory()()


def test_close_and_reopen_resumes_the_same_map(tmp_path):
    path = tmp_path / DB_NAME
    with open_memory(path, snapshot_every=1000) as memory:
        random_session(memory, 40, seed=2)
        live = memory.map.copy()
    with Store.open(path) as store:
        assert store.events_since_snapshot() == 0  # close() wrote the final snapshot
    with open_memory(path) as memory:
        assert memory.map == live
        random_session(memory, 10, seed=3)
        assert memory.store.rebuild_map() == memory.map
        assert memory.store.run_count() == 2


def test_observe_returns_the_best_match_before_the_update(tmp_path):
    with open_memory(tmp_path / DB_NAME) as memory:
        x = np.array([0.9, 0.1, 0.5])
        before = memory.map.copy()
        expected = before.locate(x)
        node = memory.observe(raw_for(x), x, learn=True, mode="sim")
        assert node == expected
        (m,) = memory.store.measurements()
        assert m.node == expected and m.learned
        assert memory.map != before


def test_observe_without_learning_leaves_the_map_alone(tmp_path):
    with open_memory(tmp_path / DB_NAME) as memory:
        before = memory.map.copy()
        x = np.array([0.2, math.nan, 0.7])
        node = memory.observe(raw_for(x), x, learn=False, mode="validate", room="unseen")
        assert node == before.locate(x)
        assert memory.map == before
        (m,) = memory.store.measurements(room="unseen")
        assert not m.learned and m.event_seq is None and m.mode == "validate"
        assert memory.store.last_event_seq() == 0


def test_no_vote_interaction_changes_no_map_statistics(tmp_path):
    with open_memory(tmp_path / DB_NAME) as memory:
        memory.record_interaction((2, 2), (0, 3), 3, source="sim", strategy="paper")
        wins, votes = memory.map.wins.copy(), memory.map.votes.copy()
        seq = memory.store.last_event_seq()
        iid = memory.record_interaction(
            (2, 2), (1, 2), None, source="buttons", strategy="paper", person="ann", room="big"
        )
        assert np.array_equal(memory.map.wins, wins)
        assert np.array_equal(memory.map.votes, votes)
        assert memory.store.last_event_seq() == seq
        last = memory.store.interactions()[-1]
        assert (last.id, last.winner, last.shown, last.person) == (iid, None, (1, 2), "ann")


def test_a_vote_is_visible_to_another_connection_when_record_returns(tmp_path):
    path = tmp_path / DB_NAME
    with open_memory(path) as memory:
        iid = memory.record_interaction((4, 5), (2, 1), 1, source="web", strategy="thompson")
        other = sqlite3.connect(path)
        try:
            row = other.execute(
                "SELECT winner, node_row, node_col, source FROM interactions WHERE id = ?", (iid,)
            ).fetchone()
            event = other.execute("SELECT kind, winner, loser FROM map_events").fetchall()
        finally:
            other.close()
        assert row == (1, 4, 5, "web")
        assert event == [("vote", 1, 2)]
        # and the live map got the vote: behaviour 1 now leads at that node
        assert memory.map.best_behavior((4, 5)) == 1


@pytest.mark.parametrize(
    ("node", "shown", "winner", "problem"),
    [
        ((0, 0), (1, 1), 1, "must differ"),
        ((0, 0), (1, 2), 3, "not one of the behaviours shown"),
        ((0, 0), (1, 4), 1, "out of range"),
        ((10, 0), (1, 2), 1, "outside the 10x10 grid"),
    ],
)
def test_bad_interactions_are_rejected_before_anything_is_written(
    tmp_path, node, shown, winner, problem
):
    with open_memory(tmp_path / DB_NAME) as memory:
        before = memory.map.copy()
        with pytest.raises(ValueError, match=problem):
            memory.record_interaction(node, shown, winner, source="sim", strategy="paper")
        assert memory.store.interactions() == []
        assert memory.map == before


def test_bad_measurement_is_rejected_before_anything_is_written(tmp_path):
    with open_memory(tmp_path / DB_NAME) as memory:
        with pytest.raises(ValueError, match="needs 3 attribute values"):
            memory.observe({}, np.array([0.1, 0.2]), learn=True, mode="sim")
        with pytest.raises(ValueError, match="every attribute of this input is missing"):
            memory.observe({}, np.full(3, math.nan), learn=True, mode="sim")
        assert memory.store.totals().measurements == 0
        assert memory.store.last_event_seq() == 0


def test_full_disk_during_observe_raises_and_changes_nothing(tmp_path):
    with open_memory(tmp_path / DB_NAME) as memory:
        conn = memory.store._conn
        pages = conn.execute("PRAGMA page_count").fetchone()[0]
        conn.execute(f"PRAGMA max_page_count={pages}")
        before = memory.map.copy()
        huge = {f"r{i}": float(i) for i in range(5000)}
        with pytest.raises(StoreError, match="disk is full"):
            memory.observe(huge, np.array([0.5, 0.5, 0.5]), learn=True, mode="sim")
        assert memory.map == before
        assert memory.store.totals().measurements == 0
        conn.execute("PRAGMA max_page_count=1073741823")


def test_a_failed_snapshot_keeps_the_record_and_is_retried(tmp_path, monkeypatch, caplog):
    with open_memory(tmp_path / DB_NAME, snapshot_every=1) as memory:
        store = memory.store
        real = store.add_snapshot
        calls: list[int] = []

        def flaky(cm: ContextMap, **kwargs: object) -> int:
            calls.append(store.last_event_seq())
            if len(calls) == 1:
                raise StoreError("disk is full (simulated)")
            return real(cm, **kwargs)  # type: ignore[arg-type]

        monkeypatch.setattr(store, "add_snapshot", flaky)
        x = np.array([0.3, 0.3, 0.3])
        memory.observe(raw_for(x), x, learn=True, mode="sim")
        assert "could not write a map snapshot" in caplog.text
        assert store.totals().measurements == 1 and store.events_since_snapshot() == 1
        memory.observe(raw_for(x), x, learn=True, mode="sim")
        assert calls == [1, 2]
        assert store.events_since_snapshot() == 0
        assert store.latest_map() == memory.map


@pytest.mark.parametrize(
    ("overrides", "problem"),
    [
        ({"attributes": ("tod", "sound", "light")}, "attributes are ['tod', 'sound', 'colour']"),
        ({"rows": 5}, "grid is 10x10, expected 5x10"),
        ({"n_behaviors": 3}, "4 behaviours, expected 3"),
        (
            {"weights": [2.0, 1.0, 1.0]},
            "tod has weight 1 in the stored map, 2 configured "
            "(set [attributes.tod] weight = 1.0 to go on with this map)",
        ),
    ],
)
def test_a_different_configured_map_is_a_clear_error(tmp_path, overrides, problem):
    path = tmp_path / DB_NAME
    open_memory(path).close()
    with pytest.raises(MapMismatchError) as info:
        open_memory(path, **overrides)
    message = str(info.value)
    assert problem in message
    assert str(path) in message and "new state dir" in message


# ---- crashes: a real process killed at the worst moments ------------------------------------

CHILD = textwrap.dedent(
    """
    import os, sys
    import numpy as np
    from app.clock import VirtualClock
    from app.context_map import ContextMap
    from app.memory import Memory
    from app.store import Store

    path, steps, where = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    store = Store.open(path)
    run = store.start_run(mode="sim", config={})
    memory = Memory.open(
        store,
        new_map_factory=lambda: ContextMap(
            n_attributes=3, seed=7, attributes=("tod", "sound", "colour")
        ),
        run_id=run, clock=VirtualClock(), snapshot_every=4,
    )
    xs = np.random.default_rng(5).random((steps + 1, 3))
    for x in xs[:steps]:
        node = memory.observe({}, x, learn=True, mode="sim")
        memory.record_interaction(node, (0, 1), 1, source="sim", strategy="paper")

    def die(*args, **kwargs):
        os._exit(17)

    if where == "after-commit":
        memory.map.update = die  # the commit happened; the process dies before applying it
    else:
        real = store.add_measurement
        def add_then_die(**kwargs):
            real(**kwargs)
            die()  # inside the transaction: the process dies before the commit
        store.add_measurement = add_then_die
    memory.observe({}, xs[steps], learn=True, mode="sim")
    raise SystemExit("not reached")
    """
)


def run_child(path: Path, steps: int, where: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(path), str(steps), where],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 17, done.stderr


def reference(steps: int, applied: int) -> ContextMap:
    cm = factory()()
    xs = np.random.default_rng(5).random((steps + 1, 3))
    for i, x in enumerate(xs[:applied]):
        node = cm.update(x)
        if i < steps:
            cm.record_vote(node, 1, 0)
    return cm


def test_kill_after_commit_is_recovered_by_replay(tmp_path):
    path = tmp_path / DB_NAME
    run_child(path, steps=9, where="after-commit")
    with Store.open(path) as store:
        assert store.totals().measurements == 10
        recovered = store.latest_map()
        assert recovered == store.rebuild_map()
    assert recovered == reference(9, applied=10)


def test_kill_before_commit_leaves_no_trace(tmp_path):
    path = tmp_path / DB_NAME
    run_child(path, steps=9, where="before-commit")
    with Store.open(path) as store:
        totals = store.totals()
        assert totals.measurements == 9 and totals.events == 18
        recovered = store.latest_map()
    assert recovered == reference(9, applied=9)
    # and the app resumes from it
    with open_memory(path) as memory:
        assert memory.map == recovered


def test_weight_differences_name_each_attribute_once_with_the_line_that_fits_the_map():
    from app.memory import weight_differences

    dims = ("time_of_drive", "room_colour.x", "room_colour.y", "humidity")
    said = weight_differences(dims, [1.0, 0.5, 0.5, 1 / 3], [1.0, 2.0, 2.0, 0.25])
    assert said == [
        "room_colour has weight 0.5 in the stored map, 2 configured "
        "(set [attributes.room_colour] weight = 0.5 to go on with this map)",
        # the line to copy has every digit: 0.333333 would still differ from the map's
        "humidity has weight 0.333333 in the stored map, 0.25 configured "
        "(set [attributes.humidity] weight = 0.3333333333333333 to go on with this map)",
    ]


def test_a_long_lived_store_keeps_two_snapshots_and_loses_no_map(tmp_path):
    """A snapshot a restart and per ``snapshot_every`` events made snapshots most of a
    long-lived robot's store; only the initial one (the replay's start) and the newest (a
    start's) are read, so the rest are dropped, and both maps are still the live one."""
    path = tmp_path / DB_NAME
    for restart in range(6):
        with open_memory(path, snapshot_every=10) as memory:
            random_session(memory, 30, seed=restart)
            live = memory.map.copy()
    with Store.open(path, create=False, readonly=True) as store:
        assert store.totals().snapshots == 2
        assert store.totals().runs == 6
        assert store.rebuild_map() == live == store.latest_map()
    with open_memory(path) as memory:
        assert memory.map == live
