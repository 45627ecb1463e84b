"""Durability of ``affecta simulate`` in a child process: SIGKILL, signals, damage, full disk."""

from __future__ import annotations

import signal
import sqlite3

from app.faults import process
from app.faults.ledger import read_acks
from app.store import Store


def test_sigkill_at_random_moments_loses_no_acknowledged_vote_and_resumes(tmp_path):
    result = process.kill_chain(5, seed=11, workdir=tmp_path, max_wait_s=1.5)
    assert result.ok, result.problems + result.data.problems
    assert result.runs == 5 and result.recoveries == 5
    assert result.data.acked_measurements > 0  # the kills did land in the middle of work
    with Store.open(tmp_path / "state" / "affecta.db", readonly=True) as store:
        runs = store.run_count()
        assert store.rebuild_map() == store.latest_map()
        stored = {i.id for i in store.interactions()}
    acked = {a.id for k in range(5) for a in read_acks(tmp_path / f"kill-{k}.jsonl") if a.id}
    assert acked <= stored
    assert runs >= 2  # killed runs that got as far as starting, and the clean resume at the end


def test_the_check_after_a_kill_sees_a_measurement_that_went_missing(tmp_path):
    result = process.signal_run(signal.SIGTERM, seed=12, workdir=tmp_path)
    assert result.ok and result.data.acked_measurements > 0
    ack_file = tmp_path / "acks.jsonl"
    victim = next(a for a in read_acks(ack_file) if a.kind == "measurement")
    db = tmp_path / "state" / "affecta.db"
    with sqlite3.connect(db) as conn:  # what a lost write would look like
        conn.execute("DELETE FROM measurements WHERE mono = ?", (victim.mono,))
    data, _, _ = process._check_after(db, ack_file, kills=1, previous_runs=0)
    assert data.lost == 1 and not data.ok


def test_sigterm_stops_the_wheels_closes_the_store_and_says_so(tmp_path):
    result = process.signal_run(signal.SIGTERM, seed=13, workdir=tmp_path)
    assert result.ok, result.problems + result.data.problems
    # within one tick, as the campaign judges it: two clock readings apart, so float error
    # (seen: 0.10000000000002274 s against the 0.1 s bound) is not lateness
    assert result.worst_latency_s is not None
    assert result.worst_latency_s <= result.bound_s + 1e-6
    assert result.recoveries == 1  # a clean run resumed the store afterwards
    assert process.INTERRUPTED in (tmp_path / "err.txt").read_text()


def test_a_damaged_or_truncated_store_is_refused_with_its_name_and_kept_as_it_was(tmp_path):
    result = process.damaged_store_runs(seed=14, workdir=tmp_path)
    assert result.ok, result.problems
    assert result.runs == len(process.DAMAGES) == result.recoveries
    assert all("affecta.db" in note for note in result.notes)


def test_a_full_disk_is_reported_and_the_acknowledged_data_kept(tmp_path, monkeypatch):
    # the SQLite page limit (no root needed); the campaign uses a real tmpfs where it can
    monkeypatch.setattr(process, "_mount_tmpfs", lambda path, size_kb: False)
    result = process.full_disk_run(seed=15, workdir=tmp_path)
    assert result.ok, result.problems + result.data.problems
    assert "max_page_count" in result.notes[0]
    assert "disk is full" in result.notes[-1]
    assert result.data.acked_measurements > 0


def test_a_robot_that_never_answers_at_start_is_a_one_line_error(tmp_path):
    result = process.mute_at_start_run(seed=16, workdir=tmp_path)
    assert result.ok, result.problems
    assert result.notes[0].startswith("affecta: base: no sensor stream")
