"""Wait for person with the robot's threaded detector: only a look taken since the wait began
says someone is there.

The simulated robot's detector looks inline (a virtual clock), so it always answers with the
look it just took. The robot's runs its looks in a thread and answers with the last one
finished: these tests put that detector, with the real cascade and the simulated camera's
frames, in front of the behaviour. Between ticks they wait for the detector's own look to end
(its ``busy`` flag, polled with a bound), so no outcome depends on how fast the thread ran.
"""

from __future__ import annotations

import time

import py_trees
from py_trees.common import Status

from app.hardware.camera import PersonView
from app.hardware.person import HaarPersonDetector
from app.hardware.robot import Robot
from app.testing import services_for, simulated_robot
from behaviors.common import PERSON, FinishRound, init_blackboard
from behaviors.person import WaitForPerson

TICK_S = 0.1  # the app's [runtime] tick_s


def _settle(detector: HaarPersonDetector) -> None:
    """Until the look a tick started (if any) has finished, within a generous bound."""
    deadline = time.monotonic() + 10.0
    while detector.busy:
        assert time.monotonic() < deadline, "the detector's look never finished"
        time.sleep(0.001)


def _tick(wait: WaitForPerson, robot: Robot, detector: HaarPersonDetector) -> Status:
    wait.tick_once()
    _settle(detector)
    robot.clock.advance(TICK_S)
    robot.poll()
    return wait.status


def _until_found(wait: WaitForPerson, robot: Robot, detector: HaarPersonDetector) -> int:
    """Tick until the wait succeeds; the ticks it took."""
    for ticks in range(1, 101):
        status = _tick(wait, robot, detector)
        if status == Status.SUCCESS:
            return ticks
        assert status == Status.RUNNING
    raise AssertionError("nobody found in 10 s with someone sitting there")


def test_a_face_seen_before_the_wait_began_is_not_someone_there_now() -> None:
    """Round N finds someone; the round goes on and they leave. Round N+1's first look gets
    the detector's last finished result, round N's face: the wait once took it, and the robot
    performed to an empty room with PERSON saying someone sat there. Now it waits on, and
    finds the next person who really sits down."""
    with simulated_robot("6x5", person=PersonView(1.0)) as robot:
        assert robot.sim is not None
        detector = HaarPersonDetector(clock=robot.clock, threaded=True)
        robot.person = detector  # the robot's detector, on the simulation's clock and camera
        init_blackboard()
        wait = WaitForPerson(timeout_s=60.0, look_interval_s=0.5)
        wait.setup(services=services_for(robot))

        _until_found(wait, robot, detector)
        first = py_trees.blackboard.Blackboard.get(PERSON)
        assert first["distance_m"] > 0

        # the round goes on (measure, perform, ask) for two minutes and ends; the person
        # leaves
        robot.sim.scene.person = None
        robot.clock.advance(120.0)
        robot.poll()
        FinishRound().tick_once()
        assert detector.last.present  # the detector's last finished look still shows them

        began, looks = robot.clock.now(), wait.looks
        for _ in range(100):  # ten seconds of an empty room, a look every half second or so
            assert _tick(wait, robot, detector) == Status.RUNNING
        assert not detector.last.present and wait.looks - looks >= 15
        assert py_trees.blackboard.Blackboard.get(PERSON) == first  # nobody recorded

        robot.sim.scene.person = PersonView(1.2)
        sat_down = robot.clock.now()
        _until_found(wait, robot, detector)
        second = py_trees.blackboard.Blackboard.get(PERSON)
        assert second["at"] >= sat_down > began


def test_the_first_look_of_a_wait_is_not_taken_from_before_it() -> None:
    """With someone there from the start, the wait still looks for itself: the detector's
    first answer predates the wait (nothing finished yet), the look it started counts."""
    with simulated_robot("4x4", person=PersonView(1.5)) as robot:
        detector = HaarPersonDetector(clock=robot.clock, threaded=True)
        robot.person = detector
        init_blackboard()
        wait = WaitForPerson(timeout_s=60.0, look_interval_s=0.5)
        wait.setup(services=services_for(robot))
        ticks = _until_found(wait, robot, detector)
        # the first look started one and returned what the detector had; the second, half a
        # second later, returned that look's result
        assert wait.looks == 2 and ticks == round(0.5 / TICK_S) + 1
        person = py_trees.blackboard.Blackboard.get(PERSON)
        assert person["distance_m"] > 0 and person["at"] >= detector.last.time
