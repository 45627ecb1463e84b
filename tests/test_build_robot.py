"""build_robot: the config's devices in one object, opened and closed together, errors explained."""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import serial

from app.clock import MonotonicClock, VirtualClock
from app.config import Config, config_from_dict
from app.hardware import HardwareError, Robot, build_robot
from app.hardware import robot as robot_module
from app.hardware.antenna import NoAntenna, RoombaPwmAntenna, SimAntenna
from app.hardware.camera import OpenCVCamera, PersonView, SimCamera
from app.hardware.face import LogFace, SimFace
from app.hardware.microphone import SimMicrophone, SoundDeviceMicrophone
from app.hardware.oi import DRIVE_DIRECT, PWM_MOTORS
from app.hardware.voice import EspeakVoice, SimVoice
from app.sim.room import PAPER_ROOMS, Room

ALL_SIM_DEVICES = {
    "voice": {"backend": "sim"},
    "camera": {"backend": "sim"},
    "microphone": {"backend": "sim"},
    "antenna": {"backend": "sim"},
    "face": {"backend": "sim"},
}


def run(robot: Robot, seconds: float, tick: float = 0.01) -> None:
    """The runtime's loop in virtual time: advance, poll."""
    assert isinstance(robot.clock, VirtualClock)
    for _ in range(round(seconds / tick)):
        robot.clock.advance(tick)
        robot.poll()


def real_base_config(port: str, **sections: Any) -> Config:
    data: dict[str, Any] = {"robot": {"backend": "roomba", "port": port}, **ALL_SIM_DEVICES}
    data.update(sections)
    return config_from_dict(data)


# -- the simulated robot -------------------------------------------------------------------------


def test_default_config_builds_a_simulated_robot_driven_through_the_real_driver() -> None:
    robot = build_robot(Config())
    assert robot.simulated and robot.sim is not None
    assert isinstance(robot.clock, VirtualClock)
    assert isinstance(robot.voice, SimVoice) and isinstance(robot.camera, SimCamera)
    assert isinstance(robot.microphone, SimMicrophone) and isinstance(robot.antenna, SimAntenna)
    assert isinstance(robot.face, SimFace)
    assert robot.sim.url.startswith("sim://") and robot.sim.room.label == "6x5"
    with robot:
        assert robot.base.link_state == "up"
        start = robot.sim.roomba.pose
        robot.base.drive_direct(200, 200)
        run(robot, 0.5)
        moved = robot.sim.roomba.pose.x - start.x
        assert 0.08 < moved < 0.12  # 200 mm/s for 0.5 s, give or take a stream frame
        assert robot.base.state is not None
    assert robot.sim.roomba.wheel_velocities == (0, 0)
    assert robot.base.link_state == "closed"
    robot.close()  # idempotent


def test_close_stops_the_wheels_before_anything_else() -> None:
    robot = build_robot(config_from_dict({"antenna": {"backend": "roomba-pwm"}}))
    assert isinstance(robot.antenna, RoombaPwmAntenna)
    sim = robot.sim
    assert sim is not None
    robot.open()
    robot.base.drive_direct(150, 150)
    robot.antenna.wave(1.0, 1.0, 30.0)
    run(robot, 0.3)
    before = len(sim.roomba.command_log)
    robot.close()
    after = [(c.opcode, c.args) for c in sim.roomba.command_log[before:]]
    assert after[0] == (DRIVE_DIRECT, bytes(4)), after
    assert (PWM_MOTORS, bytes(3)) in after
    assert sim.roomba.pwm == (0, 0, 0)


def test_antenna_on_the_side_brush_reaches_the_simulated_robot_as_oi_bytes() -> None:
    robot = build_robot(config_from_dict({"antenna": {"backend": "roomba-pwm", "max_pwm": 50}}))
    assert robot.sim is not None
    with robot:
        robot.antenna.wave(1.0, 1.0, 1.0)
        sides = []
        for _ in range(60):
            run(robot, 0.02, 0.02)
            sides.append(robot.sim.roomba.pwm[1])
        assert max(sides) >= 45 and min(sides) <= -45
        assert robot.sim.roomba.pwm == (0, 0, 0)  # the 1 s pattern ended by itself
        assert not robot.antenna.waving


def test_the_world_model_can_put_a_person_in_view() -> None:
    robot = build_robot(config_from_dict({"robot": {"sim": {"seed": 3}}}))
    assert robot.sim is not None
    with robot:
        assert not robot.person.update(robot.camera.read()).present
        robot.sim.scene.person = PersonView(1.2, 0.1)
        run(robot, robot.config.person.min_interval_s)
        seen = robot.person.update(robot.camera.read())
        assert seen.present and seen.nearest is not None
        assert seen.nearest.distance_m == pytest.approx(1.2, rel=0.25)


@pytest.mark.parametrize("sim_person_m", [None, 1.4])
def test_the_simulated_camera_on_a_real_base_sees_the_configured_stand_in(
    tmp_path: Path, sim_person_m: float | None
) -> None:
    """``affecta run`` against ``affecta roomba-sim`` has no simulated world to bring people:
    without a stand-in the robot waits for a person forever, and no button vote is asked for."""
    camera = {"backend": "sim", "sim_person_m": sim_person_m}
    robot = build_robot(real_base_config(str(tmp_path / "tty"), camera=camera))
    try:
        assert robot.sim is None and isinstance(robot.camera, SimCamera)
        seen = robot.person.detect(robot.camera.read())  # (inline: the real clock's is a thread)
    finally:
        robot.close()
    if sim_person_m is None:
        assert not seen.present
    else:
        assert seen.present and seen.nearest is not None
        assert seen.nearest.distance_m == pytest.approx(sim_person_m, rel=0.25)


def test_sim_devices_share_the_room_and_the_clock() -> None:
    room = Room("green study", 3.0, 4.0, wall_hue=60, ambient_dbfs=-40.0)
    robot = build_robot(config_from_dict({"robot": {"sim": {"seed": 1}}}), room=room)
    assert robot.sim is not None and robot.sim.room is room and robot.sim.roomba.room is room
    with robot:
        robot.microphone.start(0.5)
        level = None
        while level is None:
            run(robot, 0.1)
            level = robot.microphone.poll()
        assert level == pytest.approx(-40.0, abs=0.5)
        robot.voice.say("Hello, which one fitted better?")
        assert robot.voice.speaking
        run(robot, 5.0)
        assert not robot.voice.speaking


def test_a_seed_makes_the_simulated_devices_reproducible() -> None:
    frames = []
    for _ in range(2):
        robot = build_robot(config_from_dict({"robot": {"sim": {"seed": 42}}}))
        with robot:
            frame = robot.camera.read()
            assert frame is not None
            frames.append(frame)
    assert np.array_equal(frames[0], frames[1])


def test_each_robot_gets_its_own_sim_link_and_releases_it() -> None:
    first, second = build_robot(Config()), build_robot(Config())
    assert first.sim is not None and second.sim is not None
    assert first.sim.url != second.sim.url
    with first:
        pass
    with pytest.raises(serial.SerialException, match="no simulated robot"):
        serial.serial_for_url(first.sim.url)
    second.close()


def test_backends_follow_the_config() -> None:
    robot = build_robot(
        config_from_dict({"antenna": {"backend": "none"}, "face": {"backend": "log"}})
    )
    assert isinstance(robot.antenna, NoAntenna) and isinstance(robot.face, LogFace)
    robot.close()


def test_auto_means_real_devices_on_the_real_robot(tmp_path: Path) -> None:
    config = config_from_dict({"robot": {"backend": "roomba", "port": str(tmp_path / "tty")}})
    if shutil.which("espeak-ng") is None:
        pytest.skip("espeak-ng is not installed (sudo apt install espeak-ng)")
    robot = build_robot(config)
    assert isinstance(robot.clock, MonotonicClock) and not robot.simulated
    assert isinstance(robot.voice, EspeakVoice) and isinstance(robot.camera, OpenCVCamera)
    assert isinstance(robot.microphone, SoundDeviceMicrophone)
    assert isinstance(robot.antenna, RoombaPwmAntenna) and isinstance(robot.face, LogFace)
    assert robot.base.url == str(tmp_path / "tty")
    robot.close()


def test_a_real_robot_refuses_a_virtual_clock() -> None:
    with pytest.raises(ValueError, match="needs a real clock"):
        build_robot(real_base_config("/dev/ttyUSB0"), clock=VirtualClock())


# -- errors that name the device and the fix -----------------------------------------------------


def test_missing_port_lists_the_adapters_that_are_there(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    by_id = tmp_path / "by-id"
    by_id.mkdir()
    adapter = by_id / "usb-FTDI_FT231X_USB_UART_DN01ABCD-if00-port0"
    adapter.symlink_to("/dev/null")
    monkeypatch.setattr(robot_module, "SERIAL_BY_ID", by_id)
    port = str(tmp_path / "ttyUSB7")
    robot = build_robot(real_base_config(port))
    with pytest.raises(HardwareError) as info:
        robot.open()
    assert info.value.device == "base"
    assert info.value.problem == f"no such device {port}"
    assert str(adapter) in info.value.fix
    robot.close()


def test_missing_port_with_no_adapter_says_to_plug_one_in(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(robot_module, "SERIAL_BY_ID", tmp_path / "no-by-id")
    robot = build_robot(real_base_config(str(tmp_path / "ttyUSB0")))
    with pytest.raises(HardwareError) as info:
        robot.open()
    assert "no USB-serial adapter is plugged in" in info.value.fix


@pytest.mark.parametrize(
    ("number", "problem", "fix"),
    [
        (errno.EACCES, "no permission to open", "sudo usermod -aG dialout $USER"),
        (errno.EBUSY, "is busy", "fuser"),
    ],
)
def test_port_that_will_not_open_explains_why(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, number: int, problem: str, fix: str
) -> None:
    # We run as root, so the kernel would let us in: raise the errno the kernel gives a user
    # outside 'dialout' (or when another program holds the port) at pyserial's own os.open.
    port = tmp_path / "ttyUSB0"
    port.write_bytes(b"")
    real_open = os.open

    def kernel_says_no(path: Any, flags: int, *args: Any, **kwargs: Any) -> int:
        if str(path) == str(port):
            raise OSError(number, os.strerror(number), str(path))
        return real_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(os, "open", kernel_says_no)
    robot = build_robot(real_base_config(str(port)))
    with pytest.raises(HardwareError) as info:
        robot.open()
    assert info.value.device == "base"
    assert problem in info.value.problem and fix in info.value.fix


def test_no_espeak_names_the_package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", str(tmp_path))  # nothing is installed on this PATH
    with pytest.raises(HardwareError) as info:
        build_robot(config_from_dict({"voice": {"backend": "espeak"}}))
    assert info.value.device == "voice" and "sudo apt install espeak-ng" in info.value.fix


def test_no_camera_fails_open_and_leaves_nothing_open() -> None:
    robot = build_robot(config_from_dict({"camera": {"backend": "opencv", "device": 63}}))
    assert robot.sim is not None
    with pytest.raises(HardwareError) as info:
        robot.open()
    assert info.value.device == "camera" and "/dev/video63" in info.value.fix
    assert robot.base.link_state == "closed"
    robot.close()


def test_no_microphone_fails_open_with_the_fix() -> None:
    pytest.importorskip("sounddevice")
    robot = build_robot(
        config_from_dict({"microphone": {"backend": "sounddevice", "device": "no-such-usb-mic"}})
    )
    with pytest.raises(HardwareError) as info:
        robot.open()
    assert info.value.device == "microphone" and "arecord -l" in info.value.fix
    assert robot.base.link_state == "closed"
    robot.close()


def test_paper_rooms_are_the_default_worlds() -> None:
    robot = build_robot(config_from_dict({"robot": {"sim": {"room": "2x3"}}}))
    assert robot.sim is not None and robot.sim.room == PAPER_ROOMS["2x3"]
    robot.close()
