"""Wait for a Person: look at camera frames for a face until someone sits near the robot.

The robot stands still and looks every ``look_interval_s`` (a look renders or grabs a frame
and runs the Haar detector, which costs milliseconds: looking every tick would cost more than
all the rest of the tick). A face nearer than ``max_distance_m`` is a participant (the paper's
people sat 1-2 m away). After ``timeout_s`` with nobody, the step fails and the round is
forgotten, so the task starts again with a new measurement: the robot explores more.

Only a look taken after the wait began counts. The detector may answer with an older one (on
the robot its looks run in a thread, and ``update`` returns the last finished while the new
one runs): that face sat there before this round, and may have left since.
"""

from __future__ import annotations

import logging

from py_trees.common import Status

from behaviors.common import PERSON, ROUND_KEYS, Step, reset_round

log = logging.getLogger(__name__)


class WaitForPerson(Step):
    """SUCCESS with ``PERSON`` written once a face is near; FAILURE after ``timeout_s``."""

    WRITES = (PERSON, *ROUND_KEYS)

    def __init__(
        self,
        timeout_s: float = 60.0,
        look_interval_s: float = 0.5,
        max_distance_m: float = 3.0,
        name: str = "Wait for person",
    ) -> None:
        if timeout_s <= 0 or look_interval_s <= 0 or max_distance_m <= 0:
            raise ValueError("timeout_s, look_interval_s and max_distance_m must be > 0")
        super().__init__(name=name)
        self.timeout_s = timeout_s
        self.look_interval_s = look_interval_s
        self.max_distance_m = max_distance_m
        self._since = 0.0
        self._next_look = 0.0
        #: Looks taken since setup (for tests and the status page).
        self.looks = 0

    def on_start(self) -> None:
        s = self.s
        s.robot.base.stop()
        self._since = s.clock.now()
        self._next_look = self._since
        s.robot.face.show("neutral", 0)

    def on_tick(self) -> Status:
        s = self.s
        now = s.clock.now()
        if now - self._since > self.timeout_s:
            log.info("wait for person: nobody within %.0f s; exploring again", self.timeout_s)
            reset_round(self.bb)
            return Status.FAILURE
        if now < self._next_look:
            return Status.RUNNING
        self._next_look = now + self.look_interval_s
        self.looks += 1
        detection = s.robot.person.update(s.robot.camera.read())
        if detection.time < self._since:
            # a look from before this wait: on the robot the detector looks in its own thread
            # and answers with the last look it finished, which on a round's first look is
            # the one that ended the previous round's wait, maybe minutes ago. Whoever it saw
            # may have gone; only a look taken since the wait began says who is there now
            return Status.RUNNING
        face = detection.nearest
        if face is None or face.distance_m > self.max_distance_m:
            return Status.RUNNING
        who = s.participant()
        self.bb.set(PERSON, {"distance_m": face.distance_m, "at": now, "who": who}, overwrite=True)
        s.robot.face.show("happy", 1)
        log.info("wait for person: someone at %.1f m", face.distance_m)
        return Status.SUCCESS
