"""Fixtures for the Roomba tests: a simulated Create 2 on a ``sim://`` link, and helpers;
and the simulator served on a pty in its own process (:func:`roomba_sim_on_a_pty`).

The driver under test is the real one, talking real OI bytes through pyserial to
:class:`~app.hardware.sim_roomba.SimRoomba`; time is a :class:`~app.clock.VirtualClock` that
the helpers advance in 1 ms steps, polling the driver each step like the runtime's tick.
"""

from __future__ import annotations

import contextlib
import itertools
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from app.clock import VirtualClock
from app.hardware.protocol_sim import register_sim, unregister_sim
from app.hardware.roomba import Roomba
from app.hardware.sim_roomba import Pose, SimRoomba
from app.sim.room import Obstacle, Room

_names = itertools.count()
ROOT = Path(__file__).resolve().parent.parent

#: 1 ms in the virtual clock; a power of two fraction would avoid drift, but the driver
#: and the sim must cope with ordinary float time, so tests use ordinary steps.
STEP_S = 0.001


@dataclass
class SimLink:
    clock: VirtualClock
    sim: SimRoomba
    url: str
    name: str

    def roomba(self, **kwargs: object) -> Roomba:
        kwargs.setdefault("clock", self.clock)
        return Roomba(self.url, **kwargs)  # type: ignore[arg-type]


def make_link(
    room: Room | None = None,
    pose: Pose | tuple[float, float, float] | None = None,
    seed: int = 1,
) -> SimLink:
    clock = VirtualClock()
    room = room if room is not None else Room("test room", 2.0, 3.0)
    sim = SimRoomba(room, clock, seed=seed, start_pose=pose)
    name = f"test{next(_names)}"
    url = register_sim(name, sim)
    return SimLink(clock, sim, url, name)


@pytest.fixture
def link() -> Iterator[SimLink]:
    """A 2 x 3 m room, the robot in its middle facing +x (0.83 m from the wall)."""
    made = make_link()
    yield made
    unregister_sim(made.name)


@pytest.fixture
def obstacle_link() -> Iterator[SimLink]:
    """A 4 x 4 m room with a box 0.5 m in front of the robot."""
    room = Room("box room", 4.0, 4.0, obstacles=(Obstacle(2.5, 1.5, 3.0, 2.5),))
    made = make_link(room, pose=(1.5, 2.0, 0.0))
    yield made
    unregister_sim(made.name)


def run(link: SimLink, roomba: Roomba | None, seconds: float, step: float = STEP_S) -> None:
    """Let ``seconds`` of virtual time pass, polling the driver every ``step``."""
    end = link.clock.now() + seconds
    while link.clock.now() < end - 1e-12:
        link.clock.advance(step)
        if roomba is not None:
            roomba.poll()


def run_until(
    link: SimLink, roomba: Roomba, predicate: object, timeout: float, step: float = STEP_S
) -> bool:
    """Advance and poll until ``predicate()`` is true; False after ``timeout`` seconds."""
    assert callable(predicate)
    end = link.clock.now() + timeout
    while link.clock.now() < end:
        link.clock.advance(step)
        roomba.poll()
        if predicate():
            return True
    return False


@contextlib.contextmanager
def roomba_sim_on_a_pty(status_file: Path, *extra: str) -> Iterator[str]:
    """``affecta roomba-sim`` in its own process, writing its state to ``status_file`` every
    20 ms; yields the pty a driver (in any process) opens as the robot's serial port."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "roomba-sim", *extra, "--status-file", str(status_file)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("pty: /dev/"), line
        yield line.split(":", 1)[1].strip()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
