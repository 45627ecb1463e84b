"""Assembling the robot from the config: one object holding every device it asked for.

:func:`build_robot` is the only place that knows which backend goes with which config value
(gpiozero's pin-factory idea): behaviours get a :class:`Robot` and use its devices through
the interfaces in :mod:`app.hardware.interfaces`. With ``[robot] backend = "sim"`` the drive
base is a :class:`~app.hardware.sim_roomba.SimRoomba` registered on a ``sim://`` link and
reached through the *real* driver, and ``"auto"`` devices are simulated in the same room on
the same (virtual) clock; with ``"roomba"`` they are the real ones.

Devices that can be checked without touching hardware (espeak-ng installed, OpenCV's
cascades) fail in :func:`build_robot`; devices that must be opened (serial port, camera,
microphone) fail in :meth:`Robot.open`. Either way the error is a
:class:`~app.hardware.errors.HardwareError` naming the device and the fix.
"""

from __future__ import annotations

import errno
import itertools
import logging
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING

from app.clock import Clock, MonotonicClock, VirtualClock
from app.config import Config
from app.events import EventHub
from app.hardware.errors import HardwareError
from app.hardware.interfaces import Antenna, Camera, Face, Microphone, PersonDetector, Voice
from app.sim.room import Room, room_from_label

if TYPE_CHECKING:
    from app.hardware.camera import SimScene
    from app.hardware.roomba import Roomba
    from app.hardware.sim_roomba import SimRoomba

log = logging.getLogger(__name__)

#: Where udev lists USB-serial adapters by a stable name.
SERIAL_BY_ID = Path("/dev/serial/by-id")

DIALOUT_FIX = "sudo usermod -aG dialout $USER, then log out and in again"

_sim_names = itertools.count(1)


@dataclass
class SimHandles:
    """The simulated world behind a simulated robot, for the world model and tests.

    ``roomba`` is the simulated Create 2 (its pose, bumps, PWM outputs, command log);
    ``scene`` says who the camera sees (set ``scene.person``); ``url`` is the ``sim://`` link.
    """

    roomba: SimRoomba
    room: Room
    scene: SimScene
    url: str
    name: str


@dataclass
class Robot:
    """Every device of one robot, opened and closed together.

    ``open`` opens the base, camera and microphone (in that order; if one fails the others are
    closed again); ``close`` stops the wheels and the antenna first, then releases everything,
    and may be called any number of times. ``poll`` is the runtime's per-tick call.
    """

    config: Config
    clock: Clock
    base: Roomba
    voice: Voice
    camera: Camera
    person: PersonDetector
    microphone: Microphone
    antenna: Antenna
    face: Face
    sim: SimHandles | None = None
    _opened: bool = field(default=False, repr=False)
    _closed: bool = field(default=False, repr=False)

    @property
    def simulated(self) -> bool:
        """True when the base is the simulated Create 2."""
        return self.sim is not None

    def open(self) -> Robot:
        """Open the devices that need opening; raises :class:`HardwareError`. Returns self."""
        if self._opened:
            return self
        if self._closed:
            raise RuntimeError("this robot was closed; build a new one with build_robot()")
        opened: list[str] = []
        try:
            _open_base(self.base)
            opened.append("base")
            self.camera.open()
            opened.append("camera")
            self.microphone.open()
            opened.append("microphone")
        except BaseException:
            self._release(opened)
            raise
        self._opened = True
        return self

    def poll(self) -> None:
        """One tick of the devices that need one: the base's reader and the antenna pattern."""
        if self._opened:
            self.base.poll()
        self.antenna.update()

    def close(self) -> None:
        """Wheels stopped first, then antenna, voice, and every device released; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._release(["base", "camera", "microphone"] if self._opened else [])
        self._opened = False
        if self.sim is not None:
            from app.hardware.protocol_sim import unregister_sim

            unregister_sim(self.sim.name)

    def _release(self, opened: list[str]) -> None:
        steps = [
            ("base", self.base.stop, "base" in opened),
            ("antenna", self.antenna.stop, True),
            ("voice", self.voice.cancel, True),
            ("voice", self.voice.close, True),
            ("camera", self.camera.close, "camera" in opened),
            ("microphone", self.microphone.close, "microphone" in opened),
            ("person detector", getattr(self.person, "close", _nothing), True),
            ("face", getattr(self.face, "close", _nothing), True),
            ("base", self.base.close, "base" in opened),
        ]
        for device, step, due in steps:
            if not due:
                continue
            try:
                step()
            except Exception:
                log.exception("%s: closing failed", device)

    def __enter__(self) -> Robot:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


def _nothing() -> None:
    """Nothing to release."""


# --------------------------------------------------------------------------------------------
# Errors from the serial port, explained


def serial_ports_by_id(directory: Path | None = None) -> list[str]:
    """The USB-serial adapters udev lists under /dev/serial/by-id (stable names), sorted."""
    folder = SERIAL_BY_ID if directory is None else directory
    try:
        return sorted(str(p) for p in folder.iterdir())
    except OSError:
        return []


def _errno_of(exc: BaseException) -> int | None:
    seen: BaseException | None = exc
    while seen is not None:
        number = getattr(seen, "errno", None)
        if isinstance(number, int):
            return number
        seen = seen.__cause__ or seen.__context__
    return None


def explain_port_error(port: str, exc: BaseException) -> HardwareError | None:
    """A :class:`HardwareError` with the fix for a port that would not open, if one is known."""
    from app.hardware.roomba import RoombaError

    number = _errno_of(exc)
    if number in (errno.ENOENT, errno.ENODEV, errno.ENXIO):
        ports = serial_ports_by_id()
        if ports:
            fix = "set robot.port to the robot's adapter; USB-serial adapters here: " + ", ".join(
                ports
            )
        else:
            fix = (
                "no USB-serial adapter is plugged in (/dev/serial/by-id is empty): plug in the "
                "robot's cable, then set robot.port to its /dev/serial/by-id/... name"
            )
        return RoombaError(f"no such device {port}", fix)
    if number in (errno.EACCES, errno.EPERM):
        return RoombaError(f"no permission to open {port}", DIALOUT_FIX)
    if number == errno.EBUSY:
        return RoombaError(
            f"{port} is busy", f"another program has it open (see `fuser {port}`): stop it"
        )
    return None


def _open_base(base: Roomba) -> None:
    from app.hardware.roomba import RoombaError

    try:
        base.open()
    except RoombaError as exc:
        better = explain_port_error(base.url, exc)
        if better is not None:
            raise better from exc
        raise


# --------------------------------------------------------------------------------------------
# Assembly


def _real(choice: str, config: Config) -> bool:
    """Whether an "auto" (or explicit) device choice means the real backend."""
    if choice == "auto":
        return config.robot.backend == "roomba"
    return choice not in ("sim", "none")


def _seed(config: Config, offset: int) -> int | None:
    seed = config.robot.sim.seed
    return None if seed is None else seed + offset


def build_robot(
    config: Config,
    *,
    clock: Clock | None = None,
    room: Room | None = None,
    hub: EventHub | None = None,
) -> Robot:
    """The robot the config describes, not yet opened (call :meth:`Robot.open` or use ``with``).

    ``clock`` defaults to a :class:`~app.clock.VirtualClock` for a simulated base and a
    :class:`~app.clock.MonotonicClock` for the real one; ``room`` overrides
    ``[robot.sim] room`` for the simulated base and devices; ``hub`` is the event hub the
    web face (``[face] backend = "web"``) draws from.
    """
    from app.hardware.roomba import Roomba

    simulated = config.robot.backend == "sim"
    if clock is None:
        clock = VirtualClock() if simulated else MonotonicClock()
    elif not simulated and clock.is_virtual:
        raise ValueError(
            "a real robot (robot.backend = 'roomba') needs a real clock, not a virtual one"
        )
    world = room if room is not None else room_from_label(config.robot.sim.room)
    robot_cfg = config.robot
    sensing = robot_cfg.sensing
    if sensing == "auto":
        sensing = "query" if clock.is_virtual else "stream"
    elif sensing == "query" and not clock.is_virtual:
        raise ValueError(
            "robot.sensing = 'query' reads the sensors once per tick, which only a simulation "
            "on a virtual clock does; use 'stream' (or 'auto') on a real clock"
        )

    sim: SimHandles | None = None
    if simulated:
        from app.hardware.camera import SimScene
        from app.hardware.protocol_sim import register_sim
        from app.hardware.sim_roomba import SimRoomba

        name = f"affecta-robot-{next(_sim_names)}"
        sim_roomba = SimRoomba(world, clock, seed=_seed(config, 0))
        url = register_sim(name, sim_roomba)
        sim = SimHandles(sim_roomba, world, SimScene(), url, name)
    else:
        url = robot_cfg.port
    base = Roomba(
        url,
        clock=clock,
        baudrate=robot_cfg.baudrate,
        speed_limit_mm_s=robot_cfg.speed_limit_mm_s,
        stale_limit_s=robot_cfg.stale_limit_s,
        command_timeout_s=robot_cfg.command_timeout_s,
        brc_wake=robot_cfg.brc_wake,
        sensing=sensing,
        stop_guard=robot_cfg.stop_guard and robot_cfg.backend == "roomba",
        stop_guard_hang_s=robot_cfg.stop_guard_hang_s,
    )
    try:
        scene = sim.scene if sim is not None else None
        camera = _build_camera(config, clock, world, scene)
        return Robot(
            config=config,
            clock=clock,
            base=base,
            voice=_build_voice(config, clock),
            camera=camera,
            person=_build_person(config, clock, camera.hfov_deg),
            microphone=_build_microphone(config, clock, world),
            antenna=_build_antenna(config, clock, base),
            face=_build_face(config, clock, hub),
            sim=sim,
        )
    except BaseException:
        if sim is not None:
            from app.hardware.protocol_sim import unregister_sim

            unregister_sim(sim.name)
        raise


def _build_voice(config: Config, clock: Clock) -> Voice:
    cfg = config.voice
    if _real(cfg.backend, config):
        from app.hardware.voice import EspeakVoice

        return EspeakVoice(
            rate_wpm=cfg.rate_wpm,
            volume=cfg.volume,
            name=cfg.name,
            timeout_s=cfg.timeout_s,
            audio_device=cfg.audio_device,
        )
    from app.hardware.voice import SimVoice

    return SimVoice(clock, rate_wpm=cfg.rate_wpm, volume=cfg.volume, timeout_s=cfg.timeout_s)


def _build_camera(config: Config, clock: Clock, room: Room, scene: SimScene | None) -> Camera:
    from app.hardware.camera import OpenCVCamera, PersonView, SimCamera, SimScene

    cfg = config.camera
    if _real(cfg.backend, config):
        return OpenCVCamera(
            cfg.device,
            width=cfg.width,
            height=cfg.height,
            fps=cfg.fps,
            hfov_deg=cfg.hfov_deg,
            clock=clock if not clock.is_virtual else None,
        )
    if scene is None:  # no simulated world: only the configured stand-in, if any, sits there
        scene = SimScene(None if cfg.sim_person_m is None else PersonView(cfg.sim_person_m))
    return SimCamera(
        room,
        clock,
        scene=scene,
        width=cfg.width,
        height=cfg.height,
        hfov_deg=cfg.hfov_deg,
        seed=_seed(config, 1),
    )


def _build_person(config: Config, clock: Clock, hfov_deg: float) -> PersonDetector:
    from app.hardware.person import HaarPersonDetector

    cfg = config.person
    return HaarPersonDetector(
        clock=clock,
        frame_width=cfg.frame_width,
        min_interval_s=cfg.min_interval_s,
        min_neighbors=cfg.min_neighbors,
        scale_factor=cfg.scale_factor,
        hfov_deg=hfov_deg,
        face_width_m=cfg.face_width_m,
        threaded=not clock.is_virtual,
        recheck_s=cfg.recheck_s,
        change_threshold=cfg.change_threshold,
    )


def _build_microphone(config: Config, clock: Clock, room: Room) -> Microphone:
    cfg = config.microphone
    if _real(cfg.backend, config):
        from app.hardware.microphone import SoundDeviceMicrophone

        return SoundDeviceMicrophone(
            device=cfg.device, samplerate=cfg.samplerate, window_s=cfg.window_s
        )
    from app.hardware.microphone import SimMicrophone

    return SimMicrophone(
        room, clock, samplerate=cfg.samplerate, window_s=cfg.window_s, seed=_seed(config, 2)
    )


def _build_antenna(config: Config, clock: Clock, base: Roomba) -> Antenna:
    from app.hardware.antenna import NoAntenna, RoombaPwmAntenna, SimAntenna

    cfg = config.antenna
    if cfg.backend == "none":
        return NoAntenna()
    if cfg.backend == "roomba-pwm" or (cfg.backend == "auto" and _real("auto", config)):
        return RoombaPwmAntenna(base, clock, max_pwm=cfg.max_pwm)
    return SimAntenna(clock, max_pwm=cfg.max_pwm)


def _build_face(config: Config, clock: Clock, hub: EventHub | None) -> Face:
    from app.hardware.face import LogFace, SimFace

    cfg = config.face
    if cfg.backend == "web":
        if hub is None:
            raise HardwareError(
                "face", "the web face needs the runtime's event hub", "pass hub= to build_robot"
            )
        from app.web.face import WebFace

        return WebFace(hub, clock)
    if cfg.backend == "log" or (cfg.backend == "auto" and _real("auto", config)):
        return LogFace()
    return SimFace(clock)
