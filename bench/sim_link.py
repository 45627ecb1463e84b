"""How fast the simulated base runs: SimRoomba + ``sim://`` link + the real driver, in virtual time.

The whole app loop in simulation has to run at >= 1000x real time (an ~85-minute experiment
in <= 10 s of wall time), and the base is the part that works every 15 ms of robot time: the
simulated Create 2 integrates its physics, casts its light-bump rays and encodes a 67-byte
frame; the driver parses every byte, builds a :class:`~app.hardware.roomba.SensorState` and
runs its safety checks on it. This script measures that path alone, the way the runtime
drives it (``poll()`` every 100 ms of virtual time), standing still and driving around the
paper's 6x5 m room (forward until the bumper refuses, then turning in place, so walls are hit
now and then), and prints x real time and µs per poll, for each way the driver can read the
sensors: ``stream`` (a frame every 15 ms, what a real robot sends) and ``query`` (one Query List
per poll, what a simulation on a virtual clock uses).

Run: ``.venv/bin/python bench/sim_link.py`` (``--profile`` adds a cProfile listing).
"""

from __future__ import annotations

import argparse
import cProfile
import itertools
import pstats
import sys
import time
from dataclasses import dataclass

from app.clock import VirtualClock
from app.hardware.protocol_sim import register_sim, unregister_sim
from app.hardware.roomba import MotionRefused, Roomba
from app.hardware.sim_roomba import SimRoomba
from app.sim.room import PAPER_ROOMS

#: The runtime's tick: the driver is polled this often (virtual seconds).
TICK_S = 0.1
FORWARD_MM_S = 200
TURN_MM_S = 150

_names = itertools.count()


@dataclass(frozen=True)
class LinkBench:
    """One run: virtual seconds simulated, wall seconds taken, frames through the link."""

    label: str
    sensing: str
    virtual_s: float
    wall_s: float
    frames: int
    bump_stops: int
    polls: int

    @property
    def x_real_time(self) -> float:
        return self.virtual_s / self.wall_s

    @property
    def us_per_poll(self) -> float:
        return 1e6 * self.wall_s / max(self.polls, 1)


def measure(
    seconds: float, moving: bool, seed: int = 1, room: str = "6x5", sensing: str = "stream"
) -> LinkBench:
    """Simulate ``seconds`` of robot time, standing or driving; time it with the wall clock."""
    clock = VirtualClock()
    sim = SimRoomba(PAPER_ROOMS[room], clock, seed=seed)
    name = f"bench{next(_names)}"
    roomba = Roomba(register_sim(name, sim), clock=clock, threaded=False, sensing=sensing)
    try:
        roomba.open()
        frames_before = roomba.parser_stats.frames
        ticks = round(seconds / TICK_S)
        start = time.perf_counter()
        for _ in range(ticks):
            if moving:
                try:
                    roomba.drive_direct(FORWARD_MM_S, FORWARD_MM_S)
                except MotionRefused:
                    roomba.turn_in_place(TURN_MM_S)
            clock.advance(TICK_S)
            roomba.poll()
        wall = time.perf_counter() - start
        frames = roomba.parser_stats.frames - frames_before
        stops = sum(1 for e in roomba.events if e.kind == "bump-stop")
    finally:
        roomba.close()
        unregister_sim(name)
    label = "driving" if moving else "standing"
    return LinkBench(label, sensing, ticks * TICK_S, wall, frames, stops, ticks)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1000.0, help="virtual seconds per run")
    parser.add_argument("--rounds", type=int, default=3, help="runs per case (best shown)")
    parser.add_argument("--profile", action="store_true", help="cProfile one driving run")
    args = parser.parse_args(argv)
    print(f"sim:// base, poll every {TICK_S * 1000:.0f} ms, {args.seconds:g} s of robot time")
    print(
        f"{'sensing':<9}{'case':<10}{'x real time':>13}{'µs/poll':>9}{'frames':>8}"
        f"{'bump stops':>12}"
    )
    for sensing in ("stream", "query"):
        for moving in (False, True):
            best = min(
                (
                    measure(args.seconds, moving, sensing=sensing)
                    for _ in range(max(1, args.rounds))
                ),
                key=lambda r: r.wall_s,
            )
            print(
                f"{sensing:<9}{best.label:<10}{best.x_real_time:>12.0f}x{best.us_per_poll:>9.1f}"
                f"{best.frames:>8}{best.bump_stops:>12}"
            )
    if args.profile:
        profiler = cProfile.Profile()
        profiler.runcall(measure, args.seconds, True, sensing="query")
        pstats.Stats(profiler, stream=sys.stdout).sort_stats("tottime").print_stats(25)
    return 0


if __name__ == "__main__":
    sys.exit(main())
