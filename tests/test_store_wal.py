"""A store whose write-ahead log is damaged mid-way is refused, not opened short.

SQLite reads its log only up to the first frame that fails its checksum, so a few flipped
bytes in the middle silently dropped every vote after them, and the next run's checkpoint made
that permanent. A kill only ever tears the log's tail, which must still open as before.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import pytest

from app.cli import main
from app.store import Store, StoreError, store_path
from app.testing import open_runtime
from app.wal import check_wal


@pytest.fixture
def killed_state(tmp_path: Path) -> Path:
    """A state dir as a SIGKILL leaves it: the store and its log, not checkpointed."""
    live = tmp_path / "live"
    rt = open_runtime(live, "train", room="2x3", people=3)
    try:
        rt.run(until=lambda r: r.counts.votes >= 6, seconds=3600, handle_signals=False)
        left = tmp_path / "killed"
        left.mkdir()
        for name in ("affecta.db", "affecta.db-wal"):
            shutil.copyfile(live / name, left / name)  # (between ticks: nothing half-written)
    finally:
        rt.close()
    assert (left / "affecta.db-wal").stat().st_size > 0
    return left


def _votes(state: Path) -> int:
    with Store.open(store_path(state), create=False, readonly=True) as store:
        return store.totals().votes


def _digests(state: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(state.iterdir())}


def test_a_killed_stores_log_is_whole_and_opens(killed_state):
    assert check_wal(store_path(killed_state)) is None
    assert _votes(killed_state) >= 6


def test_bytes_flipped_in_the_log_refuse_the_store_and_change_nothing(killed_state, capsys):
    wal = killed_state / "affecta.db-wal"
    data = bytearray(wal.read_bytes())
    middle = len(data) // 3
    data[middle : middle + 4] = bytes(b ^ 0xFF for b in data[middle : middle + 4])
    wal.write_bytes(bytes(data))
    before = _digests(killed_state)
    for command in (["status"], ["simulate", "--no-web", "--quiet", "--minutes", "1"]):
        assert main([*command, "--state", str(killed_state)]) == 2
        err = capsys.readouterr().err
        assert "the write-ahead log is damaged at frame" in err, err
        assert "commits after it would be lost" in err and "Nothing was changed" in err
        assert _digests(killed_state) == before  # no checkpoint made the loss permanent
    with pytest.raises(StoreError, match="write-ahead log is damaged"):
        Store.open(store_path(killed_state), create=False, readonly=True)


def test_a_damaged_log_header_refuses_the_store(killed_state, capsys):
    wal = killed_state / "affecta.db-wal"
    data = bytearray(wal.read_bytes())
    data[17] ^= 0x01  # a salt bit: the header no longer matches its checksum
    wal.write_bytes(bytes(data))
    assert main(["status", "--state", str(killed_state)]) == 2
    err = capsys.readouterr().err
    assert "the write-ahead log's header is damaged, so SQLite would ignore all" in err, err


def test_a_torn_last_frame_is_a_crash_and_still_opens(killed_state):
    votes = _votes(killed_state)
    wal = killed_state / "affecta.db-wal"
    os.truncate(wal, wal.stat().st_size - 1000)  # the last frame half-written
    assert check_wal(store_path(killed_state)) is None
    assert _votes(killed_state) >= votes - 1  # at most the last transaction, unacknowledged
