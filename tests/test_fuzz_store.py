"""Fuzzing the store loader: random bytes, and a real store file truncated, bit-flipped or with
pages overwritten. `Store.open` either refuses with a StoreError naming the file, leaving its
bytes exactly as they were, or opens it, and then every read the app makes (map, votes,
measurements, totals) answers or raises StoreError: never another exception."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from fuzz_helpers import make_real_store
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.store import Store, StoreError

FUZZ = settings(
    max_examples=150,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
PAGE = 4096


@pytest.fixture(scope="module")
def real_store(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = make_real_store(tmp_path_factory.mktemp("real") / "affecta.db")
    assert not Path(f"{path}-wal").exists()  # closed: everything is in the main file
    return path.read_bytes()


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz-store")


def read_everything(store: Store) -> None:
    """What the app reads from a store it opened: the map (both ways), votes, measurements."""
    store.totals()
    store.runs()
    store.measurements()
    store.interactions()
    store.vote_counts()
    store.map_attributes()
    if store.has_map():
        store.latest_map()
        store.rebuild_map()
    list(store.events())


def check_open(path: Path, *, readonly: bool) -> str:
    """The property for one file; returns "refused", "opened" or "read-error"."""
    before = path.read_bytes()
    try:
        store = Store.open(path, create=not readonly, readonly=readonly)
    except StoreError as exc:
        assert str(path) in str(exc), exc
        assert path.read_bytes() == before, "a refused store file was modified"
        return "refused"
    try:
        read_everything(store)
    except StoreError as exc:
        assert str(path) in str(exc), exc
        return "read-error"
    finally:
        store.close()
    return "opened"


def fresh(folder: Path, data: bytes) -> Path:
    path = folder / "affecta.db"
    for side in ("-wal", "-shm", "-journal"):
        Path(f"{path}{side}").unlink(missing_ok=True)
    path.write_bytes(data)
    return path


@FUZZ
@given(
    data=st.one_of(
        st.binary(min_size=1, max_size=5000),
        st.binary(max_size=5000).map(lambda b: b"SQLite format 3\x00" + b),
    ),
    readonly=st.booleans(),
)
def test_random_bytes_are_refused_with_a_store_error(folder, data, readonly):
    path = fresh(folder, data)
    assert check_open(path, readonly=readonly) == "refused"


@st.composite
def damaged(draw: st.DrawFn, original: bytes) -> bytes:
    data = bytearray(original)
    kind = draw(st.sampled_from(["truncate", "flip", "page", "zero"]))
    if kind == "truncate":
        del data[draw(st.integers(1, len(data) - 1)) :]
    elif kind == "flip":
        for _ in range(draw(st.integers(1, 8))):
            at = draw(st.integers(0, len(data) - 1))
            data[at] ^= 1 << draw(st.integers(0, 7))
    elif kind == "page":
        page = draw(st.integers(0, len(data) // PAGE - 1))
        noise = draw(st.binary(min_size=PAGE, max_size=PAGE))
        data[page * PAGE : (page + 1) * PAGE] = noise
    else:
        start = draw(st.integers(0, len(data) - 1))
        length = draw(st.integers(1, 512))
        data[start : start + length] = bytes(len(data[start : start + length]))
    return bytes(data)


@FUZZ
@given(data=st.data(), readonly=st.booleans())
def test_damaged_real_stores_fail_cleanly(folder, real_store, data, readonly):
    damaged_bytes = data.draw(damaged(real_store))
    path = fresh(folder, damaged_bytes)
    outcome = check_open(path, readonly=readonly)
    assert outcome in ("refused", "opened", "read-error")
    if outcome == "opened" and readonly:
        assert path.read_bytes() == damaged_bytes  # a read-only open never writes


def test_the_undamaged_store_opens_and_reads(folder, real_store):
    path = fresh(folder, real_store)
    assert check_open(path, readonly=True) == "opened"
    with Store.open(path, readonly=True) as store:
        totals = store.totals()
    assert totals.measurements == 12 and totals.votes == 9 and totals.snapshots >= 2


def test_truncation_at_every_page_boundary_is_detected(folder, real_store):
    """A store cut at a page boundary (a disk that filled up, a copy interrupted) is refused."""
    pages = len(real_store) // PAGE
    assert pages >= 3
    outcomes = []
    for keep in range(1, pages):
        path = fresh(folder, real_store[: keep * PAGE])
        outcomes.append(check_open(path, readonly=True))
    assert set(outcomes) == {"refused"}, outcomes


def test_a_copy_next_to_the_original_is_untouched(tmp_path, real_store):
    path = tmp_path / "affecta.db"
    path.write_bytes(real_store[: len(real_store) // 2])
    backup = tmp_path / "backup.db"
    shutil.copyfile(path, backup)
    with pytest.raises(StoreError, match=str(path)):
        Store.open(path)
    assert path.read_bytes() == backup.read_bytes()


@pytest.mark.parametrize(
    ("sql", "read"),
    [
        # the kinds of damage the fuzzer found: the integrity check passes, a value is junk
        ("UPDATE runs SET mode = CAST(x'ff00fe' AS TEXT)", Store.runs),
        ("UPDATE measurements SET raw = '{\"time_of_drive\": 0.' WHERE id = 3", Store.measurements),
        ("UPDATE map_events SET vector = x'00010203040506' WHERE seq = 1", Store.rebuild_map),
        ("UPDATE map_events SET node_row = 77 WHERE kind = 'vote'", Store.rebuild_map),
        ("UPDATE snapshots SET attributes = 'not json'", Store.map_attributes),
        ("UPDATE interactions SET node_row = 'x'", Store.interactions),
        ("UPDATE measurements SET node_col = 2.5", Store.measurements),
        (
            "UPDATE interactions SET shown_second = 'y' WHERE winner IS NULL "
            "OR winner = shown_first",
            Store.vote_counts,
        ),
    ],
    ids=[
        "text-not-utf8",
        "raw-not-json",
        "vector-cut",
        "vote-off-the-map",
        "attributes",
        "node-not-a-number",
        "measured-node-not-an-integer",
        "behaviour-not-a-number",
    ],
)
def test_values_the_integrity_check_misses_are_store_errors(tmp_path, real_store, sql, read):
    import sqlite3

    path = tmp_path / "affecta.db"
    path.write_bytes(real_store)
    conn = sqlite3.connect(path)
    with conn:
        assert conn.execute(sql).rowcount >= 1
    conn.close()
    with Store.open(path, readonly=True) as store, pytest.raises(StoreError, match=str(path)):
        read(store)


def test_a_map_event_whose_kind_a_flipped_bit_changed_names_the_damaged_file(folder, real_store):
    """The fuzzer found it: 'update' with one bit flipped ('tpdate') got past SQLite's CHECK
    (checked on write, not on read) and the replay's error did not name the file."""
    at = real_store.find(b"update")
    assert at > 0
    data = bytearray(real_store)
    data[at] ^= 0x01  # (u -> t)
    path = fresh(folder, bytes(data))
    with Store.open(path, readonly=True) as store, pytest.raises(StoreError) as damaged:
        store.rebuild_map()
    assert str(path) in str(damaged.value) and "damaged" in str(damaged.value)
    assert "'tpdate'" in str(damaged.value)
