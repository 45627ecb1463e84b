"""``affecta experiment``: one run's files, and the command line's errors."""

from __future__ import annotations

import json

import pytest

from app.cli import main


@pytest.fixture(scope="module")
def quick_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "out"
    assert main(["experiment", "--quick", "--seed", "3", "--out", str(out), "--quiet"]) == 0
    return out


def test_one_run_writes_the_summary_figures_report_and_store(quick_out, capsys):
    names = {p.name for p in quick_out.iterdir()}
    assert {
        "summary.json",
        "context_map.png",
        "fitness.png",
        "behavior_map.png",
        "report.md",
        "state",
    } <= names
    s = json.loads((quick_out / "summary.json").read_text())
    assert s["seed"] == 3 and s["strategy"] == "paper"
    assert s["interactions"] == 6 and s["measurements"] == 10
    assert s["validation"]["observers"] == 90
    text = (quick_out / "report.md").read_text()
    assert "the trained 10x10 context map" in text  # the experiment's map, as the paper's
    assert "diamonds are the paper's values" in text  # and Figure 3 draws them


def test_status_reads_the_experiments_store(quick_out, capsys):
    assert main(["status", "--state", str(quick_out / "state")]) == 0
    assert "6x5" in capsys.readouterr().out


def test_a_second_run_into_the_same_out_is_refused(quick_out, capsys):
    assert main(["experiment", "--quick", "--out", str(quick_out)]) == 2
    assert "already holds a run" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--strategy", "greedy"], "unknown strategy 'greedy'"),
        (["--strategy", "paper,thompson"], "one run takes one --strategy"),
        (["--jobs", "2"], "--jobs goes with --repeats"),
        (["--repeats", "0"], "--repeats must be >= 1"),
        (["--repeats", "2", "--jobs", "0"], "--jobs must be >= 1"),
        (["--quick", "--repeats", "100000000000000000000"], "--repeats must be <= 100000"),
        (["--quick", "--repeats", "2", "--jobs", "100000"], "--jobs must be <= 256"),
        (["--repeats", "2", "--strategy", "paper,,uniform"], "empty name"),
    ],
)
def test_bad_options_are_one_clear_line(argv, message, tmp_path, capsys):
    assert main(["experiment", "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_repeats_from_the_command_line(tmp_path, capsys):
    out = tmp_path / "rep"
    argv = [
        "experiment",
        "--quick",
        "--repeats",
        "1",
        "--strategy",
        "paper",
        "--jobs",
        "1",
        "--out",
        str(out),
        "--quiet",
    ]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "paper: all findings hold in" in printed
    s = json.loads((out / "summary.json").read_text())
    assert s["strategies"] == ["paper"] and s["seeds"] == [1]
    assert s["aggregate"]["paper"]["runs"] == 1
    text = (out / "report.md").read_text()
    assert "How often the paper's findings hold" in text
    assert "REDUCED protocol" in text and "the full protocol" not in text  # (--quick)
    assert s["jobs"] == 1 and "with 1 process." in text


def test_the_report_gives_the_processes_used_not_the_ones_asked_for(tmp_path, capsys):
    """One run on --jobs 8 uses one process: 8 would misstate what the wall time bought."""
    out = tmp_path / "rep"
    argv = ["experiment", "--quick", "--repeats", "1", "--strategy", "paper", "--jobs", "8"]
    assert main([*argv, "--out", str(out), "--quiet"]) == 0
    assert json.loads((out / "summary.json").read_text())["jobs"] == 1
    assert "with 1 process." in (out / "report.md").read_text()
    assert main([*argv, "--out", str(out), "--quiet"]) == 0  # every run read back
    assert json.loads((out / "summary.json").read_text())["jobs"] == 0
    assert "(no run made)" in (out / "report.md").read_text()


def test_an_out_that_is_a_file_is_refused_before_the_run(tmp_path, capsys):
    taken = tmp_path / "taken"
    taken.write_text("a user's file")
    assert main(["experiment", "--quick", "--out", str(taken)]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "exists and is not a directory" in err and "Traceback" not in err
    assert taken.read_text() == "a user's file"


@pytest.mark.parametrize("repeats", [None, "2"])
def test_a_report_name_taken_by_a_directory_is_refused_before_the_run(repeats, tmp_path, capsys):
    out = tmp_path / "out"
    (out / "report.md").mkdir(parents=True)
    argv = ["experiment", "--quick", "--out", str(out)]
    if repeats is not None:
        argv += ["--repeats", repeats, "--jobs", "1"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "report.md: exists and is not a file" in err and "Traceback" not in err
    assert not (out / "state").exists()  # nothing ran, so a second try is not refused
    assert not (out / "runs").exists() or not any((out / "runs").iterdir())


def test_a_quick_report_says_it_is_the_reduced_protocol(quick_out):
    text = (quick_out / "report.md").read_text()
    assert "REDUCED protocol: --quick" in text.splitlines()[0]
    assert "This is the reduced protocol" in text


def test_the_report_says_what_is_simulated_and_differs_from_the_papers_study(quick_out):
    text = " ".join((quick_out / "report.md").read_text().split())
    assert "validation observers are simulated people" in text
    assert "none gives the 1-10 ratings" in text and "spans the whole grid" in text


def test_the_report_says_what_the_simulated_people_were_made_to_prefer(quick_out):
    from app.sim.people import PreferenceModel
    from app.sim.room import room_from_label
    from app.stats import binomial_test

    s = json.loads((quick_out / "summary.json").read_text())
    model = PreferenceModel()
    planted = s["people_model"]
    for room, entry in planted["rooms"].items():
        area = room_from_label(room).area
        assert entry["true_best"] == model.true_best(area)
        assert entry["expected_fitness"] == pytest.approx(list(model.expected_fitness(area)))
    n = s["validation"]["observers"]
    k = planted["significant_from"]
    assert binomial_test(k, n) < 0.05 <= binomial_test(k - 1, n)
    chances = [p["p_significant"] for p in planted["validation_picks"]]
    preferring = [p["preferring"] for p in planted["validation_picks"]]
    # the more observers are expected to prefer a pick, the likelier a significant count
    assert sorted(range(4), key=chances.__getitem__) == sorted(range(4), key=preferring.__getitem__)
    text = (quick_out / "report.md").read_text()
    assert "## What the simulated people were made to prefer" in text
    assert "tuned so that the paper's rooms come out as the paper found them" in text


def test_a_bad_behaviour_table_is_one_line_before_any_run(tmp_path, capsys):
    table = tmp_path / "table.toml"
    table.write_text("[pattern\n")
    config = tmp_path / "affecta.toml"
    config.write_text('[tree]\nbehaviors_file = "table.toml"\n')
    out = tmp_path / "out"
    assert main(["experiment", "--config", str(config), "--quick", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith("affecta: tree.behaviors_file = 'table.toml': ") and "not valid TOML" in err
    )
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (out / "state").exists()  # (refused before the run, not after it)


def test_a_dead_worker_is_one_line_that_says_how_to_resume(tmp_path, capsys, monkeypatch):
    import app.experiment.repeats as repeats

    def dies(*args, **kwargs):
        raise repeats.WorkerDied("a worker process died (killed, or out of memory?) ...")

    monkeypatch.setattr(repeats, "run_repeats", dies)
    argv = ["experiment", "--quick", "--repeats", "2", "--out", str(tmp_path / "o"), "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("affecta: a worker process died") and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_a_run_file_that_cannot_be_written_is_one_line(tmp_path, capsys, monkeypatch):
    import errno
    from pathlib import Path

    real = Path.write_text

    def write_text(self, *args, **kwargs):
        if self.suffix == ".part":
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", write_text)
    out = tmp_path / "o"
    argv = ["experiment", "--quick", "--repeats", "1", "--strategy", "paper", "--jobs", "1"]
    assert main([*argv, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"affecta: {out}: cannot write a run's summary: ") and "No space" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_runs_of_another_experiment_are_one_line_and_kept(tmp_path, capsys):
    out = tmp_path / "o"
    argv = ["experiment", "--quick", "--repeats", "1", "--strategy", "paper", "--jobs", "1"]
    argv += ["--quiet", "--out", str(out)]
    assert main(argv) == 0
    path = out / "runs" / "paper-1.json"
    data = json.loads(path.read_text())
    data["protocol"]["observers"] += 1  # (as a run made with another protocol)
    path.write_text(json.dumps(data))
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "holds runs of another config or protocol (paper-1.json)" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert json.loads(path.read_text()) == data


def test_sigterm_during_a_repeat_is_handled_like_ctrl_c(tmp_path, capsys, monkeypatch):
    import os
    import signal
    import time

    import app.experiment.repeats as repeats

    class NotHandled(Exception):
        pass

    def test_handler(signum, frame):  # (what SIGTERM would do without the command's own)
        raise NotHandled

    def terminated(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(30)
        pytest.fail("SIGTERM did not end the repeat")

    monkeypatch.setattr(repeats, "run_repeats", terminated)
    previous = signal.signal(signal.SIGTERM, test_handler)
    try:
        argv = ["experiment", "--quick", "--repeats", "2", "--out", str(tmp_path / "o")]
        assert main([*argv, "--quiet"]) == 130
        assert signal.getsignal(signal.SIGTERM) is test_handler  # (put back afterwards)
    finally:
        signal.signal(signal.SIGTERM, previous)
    err = capsys.readouterr().err
    assert err.startswith("affecta: interrupted: terminated (SIGTERM)") and "resume" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
