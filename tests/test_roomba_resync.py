"""A robot that falls silent while the serial link stays up (it reset, went to sleep, or
another program paused its stream) is handshaken again: the robot comes back without anyone
touching the app, and the log says what happened."""

from __future__ import annotations

import itertools
import logging

import pytest
from roomba_fixtures import make_link, run, run_until

from app.hardware import oi
from app.hardware.protocol_sim import unregister_sim
from app.hardware.roomba import MUTE_RESYNC_S


@pytest.fixture(params=["query", "stream"])
def driver(request):
    link = make_link()
    roomba = link.roomba(sensing=request.param).open()
    run(link, roomba, 0.5)
    assert roomba.state is not None and roomba.state.oi_mode == oi.MODE_SAFE
    yield link, roomba
    roomba.close()
    unregister_sim(link.name)


@pytest.mark.parametrize(
    ("sensing", "silence"),
    [
        pytest.param("stream", oi.reset(), id="a streaming robot resets (a brown-out)"),
        pytest.param("query", oi.reset(), id="a polled robot resets"),
        # (a polled robot still answers queries when paused: only a streaming one falls silent)
        pytest.param(
            "stream", oi.pause_resume_stream(False) + oi.start(), id="another program took it"
        ),
    ],
)
def test_a_silent_robot_on_a_live_link_is_handshaken_again(sensing, silence, caplog):
    link = make_link()
    roomba = link.roomba(sensing=sensing).open()
    try:
        _silenced_then_back(link, roomba, silence, caplog)
    finally:
        roomba.close()
        unregister_sim(link.name)


def _silenced_then_back(link, roomba, silence, caplog):
    run(link, roomba, 0.5)
    assert roomba.state is not None and roomba.state.oi_mode == oi.MODE_SAFE
    roomba.drive_straight(100)
    run(link, roomba, 0.3)
    link.sim.receive(silence)  # what the robot hears from elsewhere
    seq = roomba.state.seq
    # stopped at once for stale data, as before; then, after a second of silence, Start,
    # Safe and the stream (or queries) again, and frames come back
    assert run_until(link, roomba, lambda: roomba.state.seq > seq + 3, timeout=MUTE_RESYNC_S + 2)
    assert roomba.state.oi_mode == oi.MODE_SAFE and link.sim.mode == oi.MODE_SAFE
    kinds = [e.kind for e in roomba.events]
    assert "stale-stop" in kinds and kinds.count("resync") == 1
    assert link.sim.wheel_velocities == (0, 0)  # it does not drive off on its own again
    roomba.drive_straight(100)  # and the app can drive it again
    run(link, roomba, 0.3)
    assert link.sim.wheel_velocities == (100, 100)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert any("resync" in r.getMessage() and "no sensor data" in r.getMessage() for r in warnings)


def test_a_robot_that_stays_silent_is_asked_with_back_off_not_flooded(driver):
    link, roomba = driver
    link.sim.unresponsive = True  # it hears nothing and says nothing: asleep
    run(link, roomba, 12.0)
    resyncs = [e.time for e in roomba.events if e.kind == "resync"]
    gaps = [b - a for a, b in itertools.pairwise(resyncs)]
    assert 4 <= len(resyncs) <= 8  # every 1, then 2 s (the reconnect back-off's ceiling)
    assert all(g >= MUTE_RESYNC_S - 1e-9 for g in gaps)
    assert roomba.link_state == "up"
    link.sim.unresponsive = False
    assert run_until(link, roomba, lambda: link.sim.mode == oi.MODE_SAFE, timeout=3.0)
    seq = roomba.state.seq
    assert run_until(link, roomba, lambda: roomba.state.seq > seq, timeout=1.0)


def test_a_talking_robot_is_never_handshaken_again(driver):
    link, roomba = driver
    run(link, roomba, 10.0)
    assert "resync" not in [e.kind for e in roomba.events]
    assert [r.opcode for r in link.sim.command_log].count(oi.START) == 1
