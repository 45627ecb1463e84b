"""The stop guard: a robot driven by a process that is SIGKILLed stops anyway, and a clean
close disarms the guard without a byte to the robot. Across real processes: the robot is
`affecta roomba-sim` on a pty, the app a child Python driving it with the real driver."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import pytest
from roomba_fixtures import roomba_sim_on_a_pty

from app.emergency_stop import halt_sequence, stop_sequence
from app.hardware import oi
from app.hardware.stop_guard import StopGuard

ROOT = Path(__file__).resolve().parent.parent

DRIVER = """
import os, sys, time
from app.clock import MonotonicClock
from app.hardware.roomba import MotionRefused, Roomba
robot = Roomba(sys.argv[1], clock=MonotonicClock(), stop_guard=sys.argv[2] == "1")
robot.open()
print("guard armed" if robot._guard is not None and robot._guard.armed else "no guard", flush=True)
if sys.argv[3] in ("close", "close-broken"):
    robot.drive_direct(150, 150)
    time.sleep(0.2)
    if sys.argv[3] == "close-broken":  # the port fails under the driver: its stop cannot go
        os.close(robot._serial.fileno())  # (and closed at once, before any reconnect)
    robot.close()
    print("closed", flush=True)
    time.sleep(60)
while True:  # the app at work: a drive command every tick, until it is killed
    try:
        robot.drive_direct(150, 150)
    except MotionRefused:  # (stale frames after a SIGCONT: the tree's guard holds, then goes on)
        pass
    robot.alive()  # (the runtime's beat, each tick)
    time.sleep(0.05)
"""


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """A simulated Create 2 on a pty, and the file where it writes its state every 20 ms."""
    status = tmp_path / "robot.json"
    with roomba_sim_on_a_pty(status) as port:
        yield port, status


def _robot(status: Path) -> dict:
    for _ in range(50):
        try:
            return json.loads(status.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            time.sleep(0.02)
    raise AssertionError(f"no status in {status}")


def _wait_for(status: Path, what, timeout_s: float = 5.0) -> dict:
    """The robot's state once ``what`` holds, or after ``timeout_s``. (Getting the robot to
    drive is only the setup, and once, in a full test run on this 2-core machine, it took
    longer than 5 s; the setup now waits up to 15 s, the stop under test keeps its limit.)"""
    deadline = time.monotonic() + timeout_s
    while True:
        state = _robot(status)
        if what(state) or time.monotonic() > deadline:
            return state
        time.sleep(0.02)


def _app(port: str, guard: bool, end: str) -> subprocess.Popen[str]:
    app = subprocess.Popen(
        [sys.executable, "-c", DRIVER, port, "1" if guard else "0", end],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert app.stdout is not None
    return app


@pytest.mark.parametrize("guard", [True, False])
def test_a_killed_app_leaves_the_robot_stopped_only_with_the_guard(served, guard):
    port, status = served
    app = _app(port, guard, "kill")
    try:
        assert app.stdout is not None
        assert app.stdout.readline().strip() == ("guard armed" if guard else "no guard")
        driving = _wait_for(status, lambda s: s["wheels_mm_s"] == [150, 150], timeout_s=15.0)
        assert driving["wheels_mm_s"] == [150, 150] and driving["mode"] == oi.MODE_SAFE
        os.kill(app.pid, signal.SIGKILL)
        app.wait(timeout=10)
        after = _wait_for(status, lambda s: s["wheels_mm_s"] == [0, 0], timeout_s=3.0)
    finally:
        if app.poll() is None:
            app.kill()
            app.wait()
    if guard:
        assert after["wheels_mm_s"] == [0, 0] and after["mode"] == oi.MODE_PASSIVE
    else:  # what the guard is for: the Open Interface has no timeout
        assert after["wheels_mm_s"] == [150, 150] and after["mode"] == oi.MODE_SAFE


def test_an_app_stopped_while_it_lives_on_has_its_wheels_stopped_and_they_go_on_after(served):
    """SIGSTOP (a debugger, ``kill -STOP``) cannot be caught: the app stays, its loop stands
    still, and the robot would run its last command. The guard sees the beats stop; after
    SIGCONT the driver finds the robot standing and sends its command again."""
    port, status = served
    app = _app(port, True, "kill")
    try:
        assert app.stdout is not None
        assert app.stdout.readline().strip() == "guard armed"
        driving = _wait_for(status, lambda s: s["wheels_mm_s"] == [150, 150], timeout_s=15.0)
        assert driving["wheels_mm_s"] == [150, 150]
        os.kill(app.pid, signal.SIGSTOP)
        stopped_at = time.monotonic()
        halted = _wait_for(status, lambda s: s["wheels_mm_s"] == [0, 0], timeout_s=4.0)
        took = time.monotonic() - stopped_at
        assert halted["wheels_mm_s"] == [0, 0], "still driving while the app is stopped"
        assert halted["mode"] == oi.MODE_SAFE  # the wheels only: the app's robot, as it left it
        assert took >= 0.8  # (the guard waits out its hang_s, 1 s: a slow tick is no hang)
        os.kill(app.pid, signal.SIGCONT)
        again = _wait_for(status, lambda s: s["wheels_mm_s"] == [150, 150], timeout_s=5.0)
        assert again["wheels_mm_s"] == [150, 150], app.stderr.read() if app.poll() else ""
    finally:
        os.kill(app.pid, signal.SIGCONT)
        app.kill()
        app.wait()
    assert app.stderr is not None and "has not ticked for 1 s" in app.stderr.read()


def test_a_clean_close_disarms_the_guard_without_touching_the_robot(served):
    port, status = served
    app = _app(port, True, "close")
    try:
        assert app.stdout is not None
        assert app.stdout.readline().strip() == "guard armed"
        assert app.stdout.readline().strip() == "closed"  # the driver stopped the robot itself
        stopped = _wait_for(status, lambda s: s["wheels_mm_s"] == [0, 0])
        assert stopped["mode"] == oi.MODE_PASSIVE
        commands = stopped["commands"]
        time.sleep(0.3)
        assert _robot(status)["commands"] == commands  # the released guard sent nothing
    finally:
        app.kill()
        app.wait()
    assert app.stderr is not None and "stop guard" not in app.stderr.read()


def test_a_close_that_could_not_stop_the_robot_leaves_the_stop_to_the_guard(served):
    port, status = served
    app = _app(port, True, "close-broken")
    try:
        assert app.stdout is not None
        assert app.stdout.readline().strip() == "guard armed"
        assert app.stdout.readline().strip() == "closed"
        after = _wait_for(status, lambda s: s["wheels_mm_s"] == [0, 0], timeout_s=3.0)
    finally:
        app.kill()
        app.wait()
    assert after["wheels_mm_s"] == [0, 0] and after["mode"] == oi.MODE_PASSIVE
    assert app.stderr is not None and "stop sent to the robot" in app.stderr.read()


def test_a_guard_that_cannot_open_the_port_never_says_it_is_armed(caplog):
    guard = StopGuard("/dev/affecta-no-such-port", 115200)
    with caplog.at_level("WARNING"):
        assert not guard.arm()
    assert not guard.armed
    assert "did not arm (cannot open /dev/affecta-no-such-port" in caplog.text
    assert "a SIGKILL would leave the robot driving" in caplog.text


def test_the_real_robot_is_guarded_unless_switched_off_and_the_simulated_one_never(served):
    from app.config import config_from_dict
    from app.hardware import build_robot

    port, _ = served
    sim_devices = {
        "camera": {"backend": "sim"},
        "microphone": {"backend": "sim"},
        "voice": {"backend": "sim"},
    }
    for robot_cfg, guarded in (
        ({"backend": "roomba", "port": port}, True),
        ({"backend": "roomba", "port": port, "stop_guard": False}, False),
        ({"backend": "sim"}, False),  # sim://: no other process could reach it
    ):
        robot = build_robot(config_from_dict({"robot": robot_cfg, **sim_devices}))
        try:
            robot.open()
            guard = robot.base._guard
            assert (guard is not None and guard.armed) == guarded, robot_cfg
        finally:
            robot.close()
        assert robot.base._guard is None  # released with the robot


def test_a_forked_child_does_not_keep_the_guard_waiting():
    master, slave = os.openpty()  # a bare pty as the robot's port: what arrives is read back
    try:
        tty.setraw(slave)
        guard = StopGuard(os.ttyname(slave), 115200)
        assert guard.arm()
        process = guard.process
        assert process is not None and process.stdin is not None
        child = os.fork()
        if child == 0:  # a fork without exec, as multiprocessing's fork start method makes
            time.sleep(5)
            os._exit(0)
        try:
            process.stdin.close()  # the app's end goes, as when it dies; the child's is closed
            guard.process = None
            got = b""
            deadline = time.monotonic() + 3.0
            while len(got) < len(stop_sequence()) and time.monotonic() < deadline:
                if select.select([master], [], [], 0.1)[0]:
                    got += os.read(master, 4096)
            assert got == stop_sequence()  # at once, not after the child's 5 s
            assert process.wait(timeout=3) == 0
        finally:
            os.kill(child, signal.SIGKILL)
            os.waitpid(child, 0)
    finally:
        os.close(master)
        os.close(slave)


def test_an_app_killed_while_the_guard_arms_still_gets_the_robot_stopped():
    """The app died before it read "armed" (a SIGKILL 0.6 s after start): the guard's
    "armed" meets a closed pipe. It must still send the stop, and say nothing else."""
    import subprocess
    import sys

    from app.hardware.stop_guard import GUARD_PROGRAM

    master, slave = os.openpty()
    read_end, write_end = os.pipe()
    os.close(read_end)  # nobody will read "armed"
    try:
        tty.setraw(slave)
        stop = stop_sequence()
        argv = [os.ttyname(slave), "115200", "0", stop.hex(), halt_sequence().hex(), "1.0"]
        guard = subprocess.Popen(
            [sys.executable, "-c", GUARD_PROGRAM, *argv],
            stdin=subprocess.PIPE,
            stdout=write_end,
            stderr=subprocess.PIPE,
        )
        os.close(write_end)
        write_end = -1
        assert guard.stdin is not None
        guard.stdin.close()  # the app is gone
        guard.wait(timeout=10)
        assert guard.stderr is not None
        err = guard.stderr.read()
        got = b""
        while select.select([master], [], [], 0.2)[0]:
            got += os.read(master, 4096)
        assert got == stop
        assert guard.returncode == 0, err
        text = err.decode()
        assert "stop sent" in text and "Traceback" not in text and "Exception ignored" not in text
    finally:
        if write_end >= 0:
            os.close(write_end)
        os.close(master)
        os.close(slave)
