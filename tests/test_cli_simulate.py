"""``affecta simulate``, ``status`` and ``tree`` end to end."""

from __future__ import annotations

import pytest

from app.cli import main


def test_simulate_prints_progress_and_a_summary_then_status_reads_it(tmp_path, capsys):
    state = tmp_path / "state"
    code = main(["simulate", "--state", str(state), "--minutes", "4", "--seed", "2",
                 "--people", "1", "--room", "2x3"])  # fmt: skip
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "[  1:00] train in 2x3" in err  # progress each simulated minute
    assert "simulated 4.0 min of train" in out and "real time" in out
    assert "this run:" in out and "interactions" in out
    assert main(["status", "--state", str(state)]) == 0
    out, _ = capsys.readouterr()
    assert "store: 1 runs" in out
    assert main(["status", "--state", str(state), "--transitions", "--last", "3"]) == 0
    out, _ = capsys.readouterr()
    lines = out.strip().splitlines()
    assert len(lines) == 3 and all(line.startswith("run 1 ") and "->" in line for line in lines)
    with pytest.raises(SystemExit) as refused:
        main(["status", "--state", str(state), "--transitions", "--last", "-3"])
    assert refused.value.code == 2
    assert "--last: expected an integer >= 0, not -3" in capsys.readouterr().err


def test_simulate_refuses_a_bad_room(tmp_path, capsys):
    assert main(["simulate", "--state", str(tmp_path), "--room", "big"]) == 2
    assert "--room" in capsys.readouterr().err


def test_status_without_a_store_says_so(tmp_path, capsys):
    assert main(["status", "--state", str(tmp_path)]) == 2
    assert "no store" in capsys.readouterr().err


def test_tree_draws_a_mode(capsys):
    assert main(["tree", "--mode", "validate", "--format", "unicode"]) == 0
    assert "Perform best" in capsys.readouterr().out


def test_run_refuses_the_simulated_backend(capsys):
    assert main(["run"]) == 2
    assert "affecta simulate" in capsys.readouterr().err


def test_a_damaged_older_row_fails_the_summary_in_one_line_and_keeps_the_new_run(tmp_path, capsys):
    import sqlite3

    from app.store import store_path

    state = tmp_path / "state"
    argv = ["simulate", "--state", str(state), "--minutes", "4", "--seed", "2", "--people", "1",
            "--room", "2x3", "--no-web", "--quiet"]  # fmt: skip
    assert main(argv) == 0
    capsys.readouterr()
    with sqlite3.connect(store_path(state)) as db:
        db.execute("UPDATE interactions SET room = CAST(x'fffe41' AS TEXT)")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("affecta: ") and "Traceback" not in err
    assert "this run's data was committed" in err
    with sqlite3.connect(store_path(state)) as db:
        (runs,) = db.execute("SELECT COUNT(*) FROM runs").fetchone()
        (mine,) = db.execute("SELECT COUNT(*) FROM measurements WHERE run_id = 2").fetchone()
    assert runs == 2 and mine > 0  # the second run and its measurements are in the store


@pytest.mark.parametrize("where", ["a file", "the store file"])
def test_a_state_dir_that_is_a_file_is_said_to_be_one(tmp_path, capsys, where):
    state = tmp_path / "state"
    assert main(["simulate", "--state", str(state), "--minutes", "1", "--no-web", "--quiet"]) == 0
    capsys.readouterr()
    target = tmp_path / "notes.txt" if where == "a file" else state / "affecta.db"
    if where == "a file":
        target.write_text("not a state dir\n")
    for command in (["status"], ["map", "show"], ["simulate", "--no-web", "--quiet"]):
        assert main([*command, "--state", str(target)]) == 2
        err = capsys.readouterr().err
        assert f"{target}: not a directory (from --state)" in err, err
        assert ("give the directory that holds it" in err) == (where == "the store file")


def test_a_mistyped_option_shows_the_commands_own_usage(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["simulate", "--minuts", "5"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: affecta simulate ")
    assert err.strip().endswith("affecta: error: unrecognized arguments: --minuts 5")


def test_a_vote_taken_just_before_a_stop_is_in_the_printed_summary(tmp_path, capsys, monkeypatch):
    """A web vote accepted just before Ctrl-C is recorded as the runtime closes (the tree's
    shutdown); the summary, read before that, printed one vote fewer than the store held."""
    import os
    import re
    import signal

    from app.runtime import Runtime
    from app.store import Store, store_path

    real_run = Runtime.run

    def vote_then_stop(self, **kwargs):
        def asking(r):
            tip = r.root.tip()
            return tip is not None and tip.name == "Ask which fitted"

        assert real_run(self, until=asking, seconds=900, handle_signals=False) == "until"
        question = self.votebox.current

        voted = []

        def stop(r):  # a web vote, then systemctl stop, between two ticks
            if not voted:
                voted.append(r.votebox.submit(question.id, "first", source="web", now=r.now))
                os.kill(os.getpid(), signal.SIGTERM)
            return False

        return real_run(self, until=stop, **kwargs)

    monkeypatch.setattr(Runtime, "run", vote_then_stop)
    config = tmp_path / "affecta.toml"
    config.write_text("[sim]\nno_answer = 1.0\n")  # (only the web vote answers)
    state = tmp_path / "state"
    code = main(["simulate", "--config", str(config), "--state", str(state), "--seed", "2",
                 "--people", "1", "--room", "2x3", "--no-web", "--quiet"])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 130
    with Store.open(store_path(state), create=False, readonly=True) as store:
        votes = store.totals().votes
    assert votes == 1
    (this_run,) = re.findall(r"this run: .*?(\d+) votes", out)
    (stored,) = re.findall(r"store: .*?(\d+) votes", out)
    assert int(this_run) == int(stored) == votes


def test_simulate_takes_a_participant_code_as_run_does(tmp_path, capsys):
    """A dry run of a study's participant handling needs its real codes, not sim-person-1."""
    from app.store import Store, store_path

    state = tmp_path / "state"
    assert main(["simulate", "--state", str(state), "--minutes", "4", "--seed", "2",
                 "--people", "1", "--room", "2x3", "--no-web", "--quiet",
                 "--participant", " P01 "]) == 0  # fmt: skip
    with Store.open(store_path(state), create=False, readonly=True) as store:
        people = {i.person for i in store.interactions()}
        (run,) = store.runs()
    assert people == {"P01"} and run.participant == "P01"


def test_a_run_that_fails_before_its_loop_is_recorded_as_ended_by_an_error(tmp_path, capsys):
    """Between opening the robot and its loop (the web page, --pace, a SIGTERM) a failure
    was recorded as a clean end, 'closed', as if the run had done its work."""
    from app.store import Store, store_path

    state = tmp_path / "state"
    assert main(["simulate", "--state", str(state), "--minutes", "1", "--no-web", "--quiet",
                 "--pace", "0"]) == 2  # fmt: skip
    assert "--pace must be > 0" in capsys.readouterr().err
    with Store.open(store_path(state), create=False, readonly=True) as store:
        (run,) = store.runs()
    assert run.stop_reason == "error" and run.ended_wall is not None


def test_status_says_which_runs_ended_with_an_error(tmp_path, capsys):
    """An error ends a run cleanly on record (the robot was stopped), but a study must be
    told: status listed only the runs with no end."""
    state = tmp_path / "state"
    assert main(["simulate", "--state", str(state), "--minutes", "1", "--no-web", "--quiet",
                 "--pace", "0"]) == 2  # fmt: skip
    assert main(["simulate", "--state", str(state), "--minutes", "1", "--no-web",
                 "--quiet"]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["status", "--state", str(state)]) == 0
    out = capsys.readouterr().out
    assert (
        "store: 1 run(s) ended with an error (the robot stopped; its log says which): run 1" in out
    )
    assert "no end recorded" not in out
