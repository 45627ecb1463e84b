"""The simulated world: people the camera sees, their votes through the vote box, rooms."""

from __future__ import annotations

from app.clock import VirtualClock
from app.hardware import build_robot
from app.sim.world import SimWorld
from app.testing import sim_config
from app.votes import VoteBox


def _world(**kw):
    world = SimWorld("6x5", gap_s=5.0, seed=3, **kw)
    robot = build_robot(
        sim_config(3, person={"frame_width": 400}), clock=VirtualClock(), room=world.room
    ).open()
    box = VoteBox()
    world.attach(robot, box)
    return world, robot, box


def test_a_present_person_is_seen_by_the_real_detector_and_answers_after_their_delay():
    world, robot, box = _world()
    try:
        (person,) = world.add_people(1, start=0.0)
        robot.clock.advance(person.arrives + 1)
        detection = robot.person.detect(robot.camera.read())
        assert detection.present
        assert abs(detection.nearest.distance_m - person.distance_m) < 0.5
        q = box.open((0, 0), 1, 2, labels=("1", "2"), now=robot.clock.now(), timeout_s=30)
        world.step(robot.clock.now())
        assert box.answer_for(q.id) is None  # they take their time
        robot.clock.advance(person.answer_delay_s)
        world.step(robot.clock.now())
        answer = box.answer_for(q.id)
        assert answer is not None and answer.source == "sim"
    finally:
        robot.close()


def test_nobody_there_means_no_face_and_no_answer():
    world, robot, box = _world()
    try:
        assert not robot.person.detect(robot.camera.read()).present
        q = box.open((0, 0), 0, 1, labels=("0", "1"), now=robot.clock.now(), timeout_s=10)
        robot.clock.advance(20)
        world.step(robot.clock.now())
        assert box.answer_for(q.id) is None
    finally:
        robot.close()


def test_set_room_moves_the_robot_and_every_simulated_sense():
    world, robot, _ = _world()
    try:
        world.set_room("2x3")
        assert world.room_label == "2x3"
        assert robot.sim.roomba.room.label == "2x3"
        assert robot.camera.room.label == "2x3" and robot.microphone.room.label == "2x3"
        pose = robot.sim.roomba.pose
        assert (pose.x, pose.y) == (1.0, 1.5)
        assert [label for _, label in world.rooms] == ["6x5", "2x3"]
    finally:
        robot.close()


def test_seeded_worlds_schedule_the_same_people():
    a = SimWorld("6x5", seed=5).add_people(3, start=0.0)
    b = SimWorld("6x5", seed=5).add_people(3, start=0.0)
    assert a == b


def test_switching_rooms_gives_the_new_rooms_walls():
    """After set_room the robot bumps the new room's walls, not the old room's."""
    from app.clock import VirtualClock
    from app.hardware.sim_roomba import SimRoomba
    from app.sim.room import PAPER_ROOMS

    def drive_until_bump(sim: SimRoomba, clock: VirtualClock) -> float:
        sim.receive(bytes([128, 131, 145, 0, 200, 0, 200]))  # start, safe, 200 mm/s both wheels
        start = clock.now()
        while not sim.bumps and clock.now() - start < 60:
            clock.advance(0.015)
            sim.read()
        return clock.now() - start

    clock = VirtualClock()
    moved = SimRoomba(PAPER_ROOMS["6x5"], clock, seed=1)
    moved.relocate(PAPER_ROOMS["2x3"])
    fresh = SimRoomba(PAPER_ROOMS["2x3"], VirtualClock(), seed=1)
    t_moved = drive_until_bump(moved, clock)
    t_fresh = drive_until_bump(fresh, fresh.clock)
    assert abs(t_moved - t_fresh) < 0.05
    assert t_moved < 5  # 1 m to the wall of the 2x3 room at 0.2 m/s, not 3 m as in the 6x5
