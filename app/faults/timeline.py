"""Stop latencies read from the simulated Create 2's own logs, in its own (virtual) time.

The simulator time-stamps every command it received (``command_log``), every contact onset
(``bump_onsets``) and every moment its wheels went from moving to stopped (``wheel_stops``),
at the instant its physics was at when the bytes arrived. So the latency measured here is the
robot's, not the driver's opinion of it: from a fault's onset (or a bump) to the wheels
actually standing still.
"""

from __future__ import annotations

import bisect
import struct
from dataclasses import dataclass
from typing import Any

from app.hardware import oi


@dataclass(frozen=True)
class Stop:
    """How long the wheels kept turning after ``onset``; ``latency_s`` None: never stopped."""

    onset: float
    latency_s: float | None
    moving_at_onset: bool


def first_stop_after(sim: Any, t: float) -> float | None:
    """The first instant at or after ``t`` the simulated wheels went from moving to stopped."""
    stops = sim.wheel_stops
    i = bisect.bisect_left(stops, t - 1e-12)
    return stops[i] if i < len(stops) else None


def stop_after(sim: Any, onset: float, *, moving_at_onset: bool) -> Stop:
    """The wheels' stop after a fault began at ``onset`` (0 when they stood still then)."""
    if not moving_at_onset:
        return Stop(onset, 0.0, False)
    t = first_stop_after(sim, onset)
    return Stop(onset, None if t is None else t - onset, True)


def bump_stops(sim: Any, start: float, end: float) -> list[Stop]:
    """For each contact onset in ``[start, end)`` while driving with a forward component
    (the motion a pressed bumper forbids; reversing and turning in place stay allowed, as
    :func:`~app.hardware.roomba.motion_allowed` says): the time until the wheels stood still.
    """
    from app.hardware.roomba import motion_allowed

    out = []
    for onset in sim.bump_onsets:
        if start <= onset < end:
            left, right = commanded_at(sim, onset)
            if motion_allowed(left, right, "bump"):
                continue
            t = first_stop_after(sim, onset)
            out.append(Stop(onset, None if t is None else t - onset, True))
    return out


def commanded_at(sim: Any, t: float) -> tuple[int, int]:
    """The (left, right) wheel speeds of the last drive command the robot took before ``t``
    (a stop of the robot's own, e.g. Start or a cliff in Safe mode, counts as (0, 0))."""
    log = sim.command_log
    if getattr(log, "dropped", 0) and log and log[0].time > t:
        raise ValueError(
            f"the simulator's command log no longer reaches back to t = {t:.3f} s "
            f"({log.dropped} older commands were dropped; it starts at {log[0].time:.3f} s)"
        )
    speeds = (0, 0)
    at = -1.0
    for rec in log:
        if rec.time > t:
            break
        if rec.accepted and len(rec.args) == 4 and rec.opcode in (oi.DRIVE_DIRECT, oi.DRIVE):
            a, b = _DRIVE_DIRECT.unpack(rec.args)
            if rec.opcode == oi.DRIVE_DIRECT:
                speeds = (b, a)  # wire order: right first
            elif b == 1:
                speeds = (-a, a)
            elif b == -1:
                speeds = (a, -a)
            else:
                speeds = (a, a)
            at = rec.time
    i = bisect.bisect_right(sim.wheel_stops, t)
    if i and sim.wheel_stops[i - 1] > at:
        return (0, 0)
    return speeds


_DRIVE_DIRECT = struct.Struct(">hh")  # right, left


def drives_started(sim: Any, start: float, end: float) -> list[float]:
    """Times in ``[start, end)`` the robot accepted a drive command with a non-zero speed."""
    out = []
    for rec in sim.command_log:
        if not (start <= rec.time < end) or not rec.accepted:
            continue
        if rec.opcode == oi.DRIVE_DIRECT and len(rec.args) == 4:
            right, left = _DRIVE_DIRECT.unpack(rec.args)
            if right or left:
                out.append(rec.time)
        elif rec.opcode == oi.DRIVE and len(rec.args) == 4:
            velocity, radius = _DRIVE_DIRECT.unpack(rec.args)  # same layout: two s16
            if velocity or radius in (1, -1):  # radius +-1: turn in place
                out.append(rec.time)
    return out


__all__ = ["Stop", "bump_stops", "commanded_at", "drives_started", "first_stop_after", "stop_after"]
