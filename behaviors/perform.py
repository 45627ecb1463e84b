"""Perform a Behaviour: play one row of the behaviour table (app/data/behaviors.toml).

A performance runs, all at once and tick by tick: the shared movement pattern scaled to the
behaviour (forward, backward and turning moves, each driven until the encoders say it is done
or its time is up), the antenna waving at the behaviour's amplitude and rate while the robot
moves, the face cycling through the behaviour's expressions at its intensity, and the audio
(a sentence, or a song on the base's speaker). It ends when the moves and the audio are done
and at least ``min_duration_s`` has passed (never later than the tree's ``perform_limit_s``).
Intensity 0 in the built-in table has no movement and no gesture: the face and the voice only.

Pre-empted (a bump: the safety guard takes over), :meth:`Performance.stop` stops the wheels,
the antenna, the voice and resets the face. A forward move the driver refuses (the bumper is
pressed) ends that move; the guard deals with the bump. Once the guard is done, the behaviour
is performed again from its beginning (the robot is no longer where the moves started), so the
person has seen part of it twice: the round counts that under ``INTERRUPTED``, and the store
records it with the interaction, so an analysis can tell those votes apart. After ``max_breaks``
break-offs in a round (``[tree] perform_breaks``: a room with no space for the show, a person
standing in its way) the round is given up rather than shown again without end: the pair's
interaction is recorded with no vote and the count, and the robot explores on.
"""

from __future__ import annotations

import logging
import math
from typing import Any

from py_trees.common import Status

from app.behavior_table import BehaviorSpec, BehaviorTable, Move
from app.clock import Clock
from app.hardware.oi import WHEEL_BASE_MM  # (a turn in place at v turns at 2v/WHEEL_BASE)
from app.hardware.roomba import MotionRefused
from app.web.schema import publish_speech
from behaviors.common import (
    INTERRUPTED,
    NODE,
    PAIR,
    PERFORMED,
    ROUND_KEYS,
    Services,
    Step,
    broken_off,
    reset_round,
)
from behaviors.learn import record_round

log = logging.getLogger(__name__)

#: Song slot on the base used for behaviour songs.
SONG_SLOT = 3


def move_time_limit(move: Move, speed_mm_s: int) -> float:
    """How long a move may take: twice its nominal time plus a second (then it is cut)."""
    if move.kind == "turn":
        nominal = math.radians(abs(move.size)) / (2 * speed_mm_s / WHEEL_BASE_MM)
    else:
        nominal = abs(move.size) / speed_mm_s
    return 2 * nominal + 1.0


class Performance:
    """One behaviour being performed: :meth:`begin`, then :meth:`step` each tick until True."""

    def __init__(self, table: BehaviorTable, intensity: int, robot: Any, clock: Clock) -> None:
        self.spec: BehaviorSpec = table[intensity]
        self.moves = table.scaled_moves(intensity)
        self.robot = robot
        self.clock = clock
        self._move = 0
        self._move_started = 0.0
        self._from = 0.0
        self._frame = 0
        self._next_frame = 0.0
        self._started = 0.0
        self._audio_until = 0.0
        self._running = False

    def begin(self) -> None:
        spec, robot, now = self.spec, self.robot, self.clock.now()
        self._started = now
        self._running = True
        self._frame = 0
        self._next_frame = now + spec.frame_s
        robot.face.show(spec.expressions[0], spec.intensity)
        if spec.speech is not None:
            robot.voice.say(spec.speech)
        elif spec.song is not None:
            try:
                robot.base.play_song(SONG_SLOT, list(spec.song))
            except MotionRefused as exc:  # the link is down: the song is lost, not the show
                log.warning("perform: cannot play the song (%s)", exc)
            self._audio_until = now + spec.song_s
        if spec.gestures:
            duration = sum(move_time_limit(m, spec.speed_mm_s) for m in self.moves) / 2
            duration = max(duration, spec.min_duration_s)
            robot.antenna.wave(spec.antenna_amplitude, spec.antenna_rate_hz, min(duration, 600.0))
        self._start_move(now)

    @property
    def speaking(self) -> bool:
        return self.spec.speech is not None and bool(self.robot.voice.speaking)

    def step(self) -> bool:
        """One tick of work; True once the performance is complete."""
        now = self.clock.now()
        spec = self.spec
        if now >= self._next_frame:
            self._frame = (self._frame + 1) % len(spec.expressions)
            self._next_frame = now + spec.frame_s
            self.robot.face.show(spec.expressions[self._frame], spec.intensity)
        moving = self._step_move(now)
        audio = self.speaking or now < self._audio_until
        if moving or audio or now - self._started < spec.min_duration_s:
            return False
        self.stop()
        return True

    def _start_move(self, now: float) -> None:
        self._move_started = now
        if self._move < len(self.moves):
            move = self.moves[self._move]
            base = self.robot.base
            self._from = base.angle_deg if move.kind == "turn" else base.distance_mm

    def _step_move(self, now: float) -> bool:
        """Drive the current move; False once every move is done."""
        base = self.robot.base
        while self._move < len(self.moves):
            move = self.moves[self._move]
            speed = self.spec.speed_mm_s
            if move.kind == "turn":
                done = abs(base.angle_deg - self._from) >= abs(move.size)
            else:
                done = abs(base.distance_mm - self._from) >= abs(move.size)
            late = now - self._move_started > move_time_limit(move, speed)
            if not (done or late or move.size == 0):
                try:
                    if move.kind == "forward":
                        base.drive_straight(speed)
                    elif move.kind == "backward":
                        base.drive_straight(-speed)
                    else:
                        base.turn_in_place(speed if move.size > 0 else -speed)
                    return True
                except MotionRefused as exc:
                    if exc.reason == "stale":
                        return True  # no fresh frame this tick; try again next tick
                    log.info("perform: %s move refused (%s); skipping it", move.kind, exc.reason)
            base.stop()
            self._move += 1
            self._start_move(now)
        return False

    def stop(self) -> None:
        """Wheels, antenna and voice stopped, face back to neutral. Idempotent."""
        if not self._running:
            return
        self._running = False
        robot = self.robot
        robot.base.stop()
        robot.antenna.stop()
        if self.spec.speech is not None:
            robot.voice.cancel()
        robot.face.show("neutral", 0)


class PerformBehaviour(Step):
    """Perform the ``which`` behaviour: "first"/"second" of ``PAIR``, or "best" at ``NODE``."""

    WRITES = ROUND_KEYS

    def __init__(
        self, which: str, limit_s: float = 30.0, name: str | None = None, max_breaks: int = 3
    ) -> None:
        if which not in ("first", "second", "best"):
            raise ValueError(f"which must be 'first', 'second' or 'best', got {which!r}")
        if limit_s <= 0:
            raise ValueError(f"limit_s must be > 0, got {limit_s}")
        if max_breaks < 1:
            raise ValueError(f"max_breaks must be >= 1, got {max_breaks}")
        super().__init__(name=name or f"Perform {which}")
        self.which = which
        self.limit_s = limit_s
        self.max_breaks = max_breaks
        self._performance: Performance | None = None
        self._intensity: int | None = None
        self._since = 0.0

    def _choose(self, s: Services) -> int | None:
        if self.which == "best":
            node = self.bb.get(NODE)
            if node is None:
                return None
            cm = s.memory.map
            return s.strategy.best(cm.wins[node[0], node[1]], cm.votes[node[0], node[1]])
        pair = self.bb.get(PAIR)
        if pair is None:
            return None
        return int(pair[0] if self.which == "first" else pair[1])

    def on_start(self) -> None:
        s = self.s
        self._intensity = self._choose(s)
        self._performance = None
        if self._intensity is None or broken_off(self.bb) >= self.max_breaks:
            return
        self._since = s.clock.now()
        self._performance = Performance(s.table, self._intensity, s.robot, s.clock)
        self._performance.begin()
        if self._performance.spec.speech is not None:
            publish_speech(s.hub, s.clock.now(), text=self._performance.spec.speech, speaking=True)
        log.info("perform %s: behaviour %s", self.which, s.table.label(self._intensity))

    def on_tick(self) -> Status:
        if self._intensity is not None and (breaks := broken_off(self.bb)) >= self.max_breaks:
            return self._give_up(breaks)
        if self._performance is None:
            # forget the round, so the next pass measures anew: a failed step that stayed
            # "done" before it would be failed again on every tick, never measuring again
            log.warning(
                "perform %s: nothing to perform (no pair, or no votes at the node); "
                "measuring again",
                self.which,
            )
            reset_round(self.bb)
            return Status.FAILURE
        finished = self._performance.step()
        if not finished and self.s.clock.now() - self._since > self.limit_s:
            log.warning("perform %s: cut short after %.0f s", self.which, self.limit_s)
            finished = True
        if not finished:
            return Status.RUNNING
        performed = list(self.bb.get(PERFORMED) or [])
        performed.append(self._intensity)
        self.bb.set(PERFORMED, performed, overwrite=True)
        return Status.SUCCESS

    def _give_up(self, breaks: int) -> Status:
        """The show was broken off ``max_breaks`` times this round: record the pair shown
        (when this round has one) with no vote, forget the round and fail, so the robot
        explores on instead of starting the show again without end."""
        log.warning(
            "perform %s: broken off %d times this round; giving the round up (no vote) and "
            "exploring on",
            self.which,
            breaks,
        )
        if self.which != "best":
            record_round(self.bb, self.s, None)
        reset_round(self.bb)
        return Status.FAILURE

    def on_stop(self, new_status: Status) -> None:
        if self._performance is not None:
            if new_status == Status.INVALID:  # pre-empted mid-show: it will start over
                count = broken_off(self.bb) + 1
                self.bb.set(INTERRUPTED, count, overwrite=True)
                log.info("perform %s: broken off (%d this round)", self.which, count)
            speech = self._performance.spec.speech
            self._performance.stop()
            self._performance = None
            if speech is not None:
                publish_speech(self.s.hub, self.s.clock.now(), text=speech, speaking=False)
