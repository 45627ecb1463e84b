"""`affecta run`'s ways to end badly.

A robot cable pulled before the stop: nothing can reach the robot, so the app must say the
robot may still be driving and exit non-zero (under systemd, that is what runs ExecStopPost's
stop-base), never "stopped" and 0. Across real processes: the robot is `affecta roomba-sim` on
a pty; killing it takes the pty away, as an unplugged USB adapter takes its tty.

A disk that fills while the robot runs: one line and exit 2, as `affecta simulate` says it,
not a traceback (under systemd's Restart=on-failure, a restart loop showing one)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _wait_for(what, timeout_s: float, every_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if what():
            return True
        time.sleep(every_s)
    return False


def _driving(status: Path) -> bool:
    try:
        state = json.loads(status.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return False
    return bool(state["wheels_mm_s"] != [0, 0])


def _run_until_unplugged(tmp_path: Path) -> tuple[int, str, Path]:
    status = tmp_path / "robot.json"
    robot = subprocess.Popen(
        [sys.executable, "-m", "app", "roomba-sim", "--status-file", str(status)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    app = None
    try:
        assert robot.stdout is not None
        line = robot.stdout.readline()
        assert line.startswith("pty: /dev/"), line
        port = line.split(":", 1)[1].strip()
        config = tmp_path / "robot.toml"
        config.write_text(
            f'[robot]\nbackend = "roomba"\nport = "{port}"\n'
            '[camera]\nbackend = "sim"\n[microphone]\nbackend = "sim"\n'
            '[voice]\nbackend = "sim"\n[web]\nenabled = false\n'
        )
        state = tmp_path / "state"
        app = subprocess.Popen(
            [sys.executable, "-m", "app", "run", "--config", str(config), "--state", str(state),
             "--votes", "none"],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        assert _wait_for(lambda: _driving(status), timeout_s=60.0), "the robot never drove"
        robot.kill()  # the cable is pulled while the robot drives
        robot.wait(timeout=10)
        time.sleep(1.0)  # the app notices its link is gone
        app.send_signal(signal.SIGTERM)
        _, err = app.communicate(timeout=60)
        return app.returncode, err, state
    finally:
        for process in (app, robot):
            if process is not None and process.poll() is None:
                process.kill()
                process.wait()


def test_a_robot_unplugged_before_the_stop_is_said_to_be_possibly_driving(tmp_path):
    code, err, state = _run_until_unplugged(tmp_path)
    assert code == 1, err
    assert "the robot could not be stopped" in err and "may still be driving" in err
    # the guard says what happened: the app shut down, it did not die
    assert "the app could not stop the robot itself" in err
    assert "the app died" not in err
    assert "Traceback" not in err
    # and the store was closed whole: a status reads it
    done = subprocess.run(
        [sys.executable, "-m", "app", "status", "--state", str(state)],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0 and "store: 1 runs" in done.stdout, done.stdout + done.stderr


def test_a_disk_that_fills_while_the_robot_runs_is_one_line_and_keeps_what_was_committed(
    tmp_path, monkeypatch, capsys
):
    from app import runtime
    from app.cli import main
    from app.faults.child import _install_page_limit
    from app.sim.world import SimWorld
    from app.store import Store, store_path
    from app.testing import quick_config

    real_open = runtime.Runtime.open.__func__  # type: ignore[attr-defined]

    def on_the_simulated_robot(cls, config, mode, **kwargs):
        # the command's own config asks for the real robot; the loop under it runs on the
        # simulated one (a virtual clock), so the disk fills within seconds
        kwargs.pop("world", None)
        quick = quick_config(1, store={"snapshot_every": 1})
        return real_open(cls, quick, mode, world=SimWorld("2x3"), **kwargs)

    monkeypatch.setattr(runtime.Runtime, "open", classmethod(on_the_simulated_robot))
    import app.store

    monkeypatch.setattr(app.store, "_connect", app.store._connect)  # put back after the test
    _install_page_limit(2)  # this process's store may grow by 2 pages: then the disk is full
    config = tmp_path / "robot.toml"
    config.write_text('[robot]\nbackend = "roomba"\nport = "/dev/ttyUSB0"\n')
    state = tmp_path / "state"
    code = main(["run", "--config", str(config), "--state", str(state), "--votes", "none",
                 "--minutes", "600"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2, err
    lines = [line for line in err.splitlines() if line.startswith("affecta:")]
    assert len(lines) == 1 and "full" in lines[0], err
    assert "what was acknowledged before is in the store" in lines[0]
    assert "Traceback" not in err
    with Store.open(store_path(state), create=False, readonly=True) as store:
        assert store.totals().measurements > 0  # what was committed is there


def test_a_transition_log_that_cannot_be_opened_is_one_line_and_records_no_run(tmp_path, capsys):
    from app.cli import main
    from app.store import Store, store_path

    state = tmp_path / "state"
    argv = ["simulate", "--state", str(state), "--minutes", "1", "--no-web", "--quiet"]
    assert main(argv) == 0
    capsys.readouterr()
    log = state / "transitions.jsonl"
    log.unlink()
    log.mkdir()  # something else in its place
    with Store.open(store_path(state), create=False, readonly=True) as store:
        runs = store.totals().runs
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "transitions.jsonl: cannot open the transition log" in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    with Store.open(store_path(state), create=False, readonly=True) as store:
        assert store.totals().runs == runs  # the refused start left no empty run behind


def test_a_busy_web_port_is_said_before_the_robot_is_opened_or_a_run_recorded(tmp_path):
    import socket

    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))
    holder.listen()
    port = holder.getsockname()[1]
    try:
        config = tmp_path / "robot.toml"
        config.write_text(  # (no robot on that port: opening it would fail differently)
            '[robot]\nbackend = "roomba"\nport = "/dev/no-such-robot"\n'
            f'[web]\nenabled = true\nhost = "127.0.0.1"\nport = {port}\n'
        )
        state = tmp_path / "state"
        result = subprocess.run(
            [sys.executable, "-m", "app", "run", "--config", str(config), "--state", str(state),
             "--votes", "none"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )  # fmt: skip
    finally:
        holder.close()
    assert result.returncode == 2, result.stderr
    assert f"affecta: web: cannot serve on 127.0.0.1:{port}" in result.stderr
    assert "no-such-robot" not in result.stderr  # the robot was never opened
    assert not (state / "affecta.db").exists()  # and no run recorded
