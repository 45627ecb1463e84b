"""SIGTERM while a command is still starting (robot open, store open, loop not yet running)
must stop the robot and close the store, as it does once the loop runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# The child runs the real `affecta simulate`. Once the robot and the store are open, the
# robot is set driving, and SIGTERM arrives while the command schedules the simulated people,
# its last step before the loop runs.
CHILD = textwrap.dedent(
    """
    import atexit, json, os, signal, sys
    import app.runtime as runtime
    import app.sim.world as world
    from app.cli import main

    seen = {}
    real_open = runtime.Runtime.open.__func__
    real_add_people = world.SimWorld.add_people

    def open_and_drive(cls, *args, **kwargs):
        rt = real_open(cls, *args, **kwargs)
        rt.robot.base.poll()
        rt.robot.base.drive_straight(150)
        seen["rt"] = rt
        seen["moving_before"] = rt.robot.sim.roomba.wheel_velocities
        return rt

    def add_people_then_terminated(self, *args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)  # handled at the next bytecode
        return real_add_people(self, *args, **kwargs)

    runtime.Runtime.open = classmethod(open_and_drive)
    world.SimWorld.add_people = add_people_then_terminated

    @atexit.register
    def report():
        rt = seen.get("rt")
        print(json.dumps({
            "moving_before": list(seen.get("moving_before", ())),
            "wheels": list(rt.robot.sim.roomba.wheel_velocities) if rt else None,
            "link": rt.robot.base.link_state if rt else None,
            "store_closed": rt.memory.store.closed if rt else None,
            "ticks": rt.ticks if rt else None,
        }), file=sys.stderr)

    sys.exit(main(sys.argv[1:]))
    """
)


def test_sigterm_before_the_loop_runs_stops_the_robot_and_closes_the_store(tmp_path):
    state = tmp_path / "state"
    env = {**os.environ, "AFFECTA_DISABLE_PLUGIN_AUTOLOAD": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, "simulate", "--state", str(state), "--no-web",
         "--minutes", "1", "--seed", "3"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 143, proc.stderr[-2000:]
    report = json.loads(proc.stderr.strip().splitlines()[-1])
    assert report["moving_before"] == [150, 150]  # it was driving when the signal came
    assert report["ticks"] == 0  # and the loop had not started
    assert report["wheels"] == [0, 0]  # stopped on the way out
    assert report["link"] == "closed" and report["store_closed"] is True
    assert "Traceback" not in proc.stderr
    # the store is whole: the next run opens it and resumes
    again = subprocess.run(
        [sys.executable, "-m", "app", "status", "--state", str(state)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert again.returncode == 0, again.stderr


def test_once_the_loop_is_over_a_ctrl_c_or_sigterm_waits_for_the_close(caplog):
    """A quick double Ctrl-C broke out of the close: a vote taken in the last moment was
    never written. During the close (``stopping()``) both signals only say so."""
    import signal
    import time

    from app.commands._common import StartupSignals

    before = signal.getsignal(signal.SIGINT)
    with StartupSignals() as signals:
        signals.stopping()
        for signo in (signal.SIGINT, signal.SIGTERM):
            os.kill(os.getpid(), signo)  # no KeyboardInterrupt, no SystemExit
            time.sleep(0.01)  # (the handler runs between bytecodes of this thread)
    assert caplog.text.count("already stopping; the store is being closed") == 2
    assert signal.getsignal(signal.SIGINT) is before  # put back as it was
