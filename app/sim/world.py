"""The simulated world around a simulated robot: the room it is in, the people who come, and
how they answer.

:class:`SimWorld` wires the pieces the hardware and people modules provide: the room is the
one the simulated Create 2 drives in (:mod:`app.hardware.sim_roomba`, through the real driver
and the real Open Interface bytes), the camera renders and the microphone hears; the
:class:`~app.sim.people.PeopleSchedule` says who sits in front of the robot when (the camera's
scene shows their face, 1-2 m away, so the real person detector finds them); and a
:class:`~app.vote_sources.SimPersonVoter` answers the robot's questions through the vote box.

The runtime calls :meth:`SimWorld.step` once per tick, after the clock advanced and the robot
was polled. An experiment (issue 6) drives a world through its API:

* :meth:`set_room` -- move the robot to another room between phases (a paper room label like
  ``"2x3"`` or a :class:`~app.sim.room.Room`); the robot is put down in the middle;
* :meth:`add_people` -- schedule more people from a given time;
* :meth:`present` / :attr:`schedule` -- who is there, who is coming.

Everything random is seeded from one seed, so a seeded world replays exactly.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from app.config import Config
from app.hardware.camera import PersonView
from app.sim.people import PeopleSchedule, PreferenceModel, SimPerson
from app.sim.room import Room, room_from_label
from app.vote_sources import SimPersonVoter
from app.votes import VoteBox

log = logging.getLogger(__name__)


class SimWorld:
    """A room, a schedule of people and their votes, around one simulated robot.

    Make it with :meth:`from_config` (or directly), then :meth:`attach` it to an opened
    simulated robot and the vote box before the first tick.
    """

    def __init__(
        self,
        room: Room | str = "6x5",
        *,
        model: PreferenceModel | None = None,
        stay_s: float = 600.0,
        gap_s: float = 30.0,
        no_answer: float = 0.0,
        seed: int | None = None,
    ) -> None:
        self.room = room_from_label(room) if isinstance(room, str) else room
        self.model = model if model is not None else PreferenceModel()
        self.schedule = PeopleSchedule(
            model=self.model, stay_s=stay_s, gap_s=gap_s, no_answer=no_answer, seed=seed
        )
        self._vote_rng = np.random.default_rng(None if seed is None else seed + 7)
        self.robot: Any = None
        self.voter: SimPersonVoter | None = None
        #: (time, label) of every room the robot was in, in order.
        self.rooms: list[tuple[float, str]] = []

    @classmethod
    def from_config(cls, config: Config, *, room: Room | str | None = None) -> SimWorld:
        """The world the config describes (``[robot.sim] room``, ``[sim]`` people)."""
        sim = config.sim
        seed = sim.seed if sim.seed is not None else config.robot.sim.seed
        return cls(
            room if room is not None else config.robot.sim.room,
            stay_s=sim.stay_s,
            gap_s=sim.gap_s,
            no_answer=sim.no_answer,
            seed=seed,
        )

    # ---- wiring ------------------------------------------------------------------------

    def attach(self, robot: Any, votebox: VoteBox) -> None:
        """Put ``robot`` (opened, simulated) in this world and answer ``votebox``'s questions."""
        if robot.sim is None:
            raise ValueError("a SimWorld needs a simulated robot (robot.backend = 'sim')")
        self.robot = robot
        robot.sim.scene.provider = self._view_at
        self.voter = SimPersonVoter(
            votebox,
            person_at=self.schedule.present_at,
            area_m2=lambda: self.room.area,
            model=self.model,
            rng=self._vote_rng,
        )
        self._move_robot_to(self.room)

    def _view_at(self, now: float) -> PersonView | None:
        person = self.schedule.present_at(now)
        if person is None:
            return None
        return PersonView(person.distance_m, math.radians(person.bearing_deg))

    # ---- what an experiment changes -----------------------------------------------------

    def set_room(self, room: Room | str) -> Room:
        """Move the robot to ``room`` (a label like "2x3" or a Room); returns the Room."""
        self.room = room_from_label(room) if isinstance(room, str) else room
        if self.robot is not None:
            self._move_robot_to(self.room)
        log.info("world: the robot is now in the %s (%s)", self.room.name, self.room.label)
        return self.room

    def _move_robot_to(self, room: Room) -> None:
        from app.hardware.sim_roomba import Pose

        sim = self.robot.sim
        sim.room = room
        sim.roomba.relocate(room, Pose(room.width / 2, room.depth / 2, 0.0))
        for device in (self.robot.camera, self.robot.microphone):
            if hasattr(device, "room"):
                device.room = room
        self.rooms.append((self.robot.clock.now(), room.label))

    def add_people(self, count: int, start: float | None = None) -> list[SimPerson]:
        """Schedule ``count`` more people, the first arriving after ``start`` (default: now)."""
        if start is None:
            start = self.robot.clock.now() if self.robot is not None else 0.0
        return self.schedule.add_people(count, start)

    def present(self, now: float) -> SimPerson | None:
        """The person in front of the robot at ``now``."""
        return self.schedule.present_at(now)

    def participant(self) -> str | None:
        """Who sits in front of the robot now ("sim-person-3": the third person of this world;
        the store records it with the run, see :class:`app.runtime.Runtime`)."""
        if self.robot is None:
            return None
        person = self.schedule.present_at(self.robot.clock.now())
        return None if person is None else f"sim-person-{person.person_id}"

    @property
    def room_label(self) -> str:
        """The current room's label ("6x5"), as the store records it."""
        return self.room.label

    # ---- the tick ----------------------------------------------------------------------

    def step(self, now: float) -> None:
        """Advance the world to ``now``: a person whose answer is due submits it."""
        if self.voter is not None:
            self.voter.poll(now)

    def close(self) -> None:
        if self.voter is not None:
            self.voter.close()
        if self.robot is not None and self.robot.sim is not None:
            self.robot.sim.scene.provider = None


__all__ = ["SimWorld"]
