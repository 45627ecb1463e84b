"""The cameras: the simulated one shows the room's colour and people; the OpenCV one grabs."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from app.clock import VirtualClock
from app.hardware.camera import OpenCVCamera, PersonView, SimCamera, SimScene
from app.hardware.errors import HardwareError
from app.hardware.interfaces import Camera
from app.sim.room import PAPER_ROOMS, Room


def upper_wall_hsv(frame: np.ndarray) -> tuple[float, float, float]:
    """Median HSV of the frame's top third (wall only, whatever the floor)."""
    hsv = cv2.cvtColor(frame[: frame.shape[0] // 3], cv2.COLOR_BGR2HSV).reshape(-1, 3)
    h, s, v = np.median(hsv, axis=0)
    return float(h), float(s), float(v)


@pytest.mark.parametrize("label", sorted(PAPER_ROOMS))
def test_sim_frame_shows_the_rooms_wall_colour(label: str) -> None:
    room = PAPER_ROOMS[label]
    camera = SimCamera(room, VirtualClock(), width=320, height=240, seed=3)
    assert isinstance(camera, Camera)
    frame = camera.read()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    hue, sat, _ = upper_wall_hsv(frame)
    assert abs(hue - room.wall_hue) <= 3
    assert abs(sat - room.wall_saturation) <= 20
    # The floor band at the bottom is not the wall colour.
    floor = cv2.cvtColor(frame[-20:], cv2.COLOR_BGR2HSV).reshape(-1, 3)
    assert np.median(floor[:, 1]) < room.wall_saturation - 30


def test_sim_frames_are_noisy_but_seeded() -> None:
    room = PAPER_ROOMS["6x5"]
    a = SimCamera(room, VirtualClock(), seed=7, width=160, height=120)
    b = SimCamera(room, VirtualClock(), seed=7, width=160, height=120)
    first, second = a.read(), a.read()
    assert np.array_equal(first, b.read())
    assert not np.array_equal(first, second)
    assert 1.0 < float(np.std(first[:30].astype(float) - second[:30].astype(float))) < 12.0


def test_changing_the_room_changes_the_wall() -> None:
    camera = SimCamera(PAPER_ROOMS["6x5"], VirtualClock(), seed=1, width=160, height=120)
    before = upper_wall_hsv(camera.read())[0]
    camera.room = Room("blue", 3, 3, wall_hue=110)
    after = upper_wall_hsv(camera.read())[0]
    assert abs(before - 20) <= 3 and abs(after - 110) <= 3


def test_a_person_appears_nearer_is_bigger() -> None:
    camera = SimCamera(PAPER_ROOMS["4x4"], VirtualClock(), noise=0, width=320, height=240)
    empty = camera.read().astype(int)
    changed = {}
    for distance in (1.0, 2.0):
        camera.scene.person = PersonView(distance)
        diff = np.abs(camera.read().astype(int) - empty).sum(axis=2) > 30
        rows = np.nonzero(diff.any(axis=1))[0]
        # The head is the widest part in the frame's upper rows (the body is clipped below).
        changed[distance] = int(diff[: rows.min() + 20].any(axis=0).sum())
    assert changed[2.0] > 10
    # Width scales with 1/distance: twice as near, about twice as wide.
    assert 1.6 < changed[1.0] / changed[2.0] < 2.4


def test_bearing_moves_the_person_left_and_right() -> None:
    camera = SimCamera(PAPER_ROOMS["4x4"], VirtualClock(), noise=0, width=320, height=240)
    empty = camera.read().astype(int)

    def centre_x(bearing: float) -> float:
        camera.scene.person = PersonView(1.5, bearing)
        diff = np.abs(camera.read().astype(int) - empty).sum(axis=2) > 30
        return float(np.nonzero(diff)[1].mean())

    assert centre_x(0.3) < 160 - 40  # positive bearing = to the robot's left = image left
    assert centre_x(-0.3) > 160 + 40
    assert abs(centre_x(0.0) - 160) < 10


def test_scene_provider_follows_the_clock() -> None:
    clock = VirtualClock()
    scene = SimScene(provider=lambda t: PersonView(1.0) if 5 <= t < 10 else None)
    camera = SimCamera(PAPER_ROOMS["2x3"], clock, scene=scene, noise=0, width=160, height=120)
    empty = camera.read()
    clock.advance(6)
    assert not np.array_equal(camera.read(), empty)
    clock.advance(5)
    assert np.array_equal(camera.read(), empty)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"distance_m": 0.0}, "distance must be 0.2..20 m"),
        ({"distance_m": 1, "bearing_rad": 2.0}, "bearing"),
    ],
)
def test_person_view_is_checked(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PersonView(**kwargs)


# -- OpenCV camera on a real video stream (a file OpenCV decodes like any capture) --------------


def write_video(path: Path, colours: list[tuple[int, int, int]]) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 15, (64, 48))
    assert writer.isOpened(), "this OpenCV cannot write MJPG video"
    for colour in colours:
        writer.write(np.full((48, 64, 3), colour, np.uint8))
    writer.release()


def test_opencv_camera_returns_the_latest_frame_then_reports_the_loss(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    video = tmp_path / "stream.avi"
    write_video(video, [(0, 0, 200)] * 20 + [(200, 0, 0)])  # red frames, then one blue
    camera = OpenCVCamera(str(video), max_failures=10, reopen_s=60)
    with caplog.at_level(logging.ERROR, logger="app.hardware.camera"):
        camera.open()
        try:
            deadline = time.monotonic() + 5
            frame = None
            while camera.frames < 21:
                assert time.monotonic() < deadline, f"only {camera.frames} frames grabbed"
                time.sleep(0.005)
            frame = camera.read()
            assert frame is not None and frame.shape == (48, 64, 3)
            b, _, r = frame[24, 32]
            assert b > 150 and r < 50, "read() should give the latest (blue) frame"
            while camera.healthy:
                assert time.monotonic() < deadline, "end of stream never made the camera unhealthy"
                time.sleep(0.01)
            assert camera.read() is None
        finally:
            camera.close()
    assert "stopped delivering frames" in caplog.text
    camera.close()  # idempotent


def test_missing_camera_names_the_fix(tmp_path: Path) -> None:
    with pytest.raises(HardwareError) as info:
        OpenCVCamera(str(tmp_path / "no-such-stream.avi")).open()
    assert info.value.device == "camera"
    assert "no camera at" in info.value.problem


def test_missing_camera_index_points_at_dev_video() -> None:
    with pytest.raises(HardwareError) as info:
        OpenCVCamera(63).open()
    assert "/dev/video63" in info.value.fix and "usermod -aG video" in info.value.fix


def test_the_scene_is_rendered_again_when_the_person_moves_and_reused_while_they_sit() -> None:
    from app.hardware.camera import PersonView, SimScene

    clock = VirtualClock()
    scene = SimScene(PersonView(1.5, 0.1))
    camera = SimCamera(PAPER_ROOMS["4x4"], clock, scene=scene, noise=0, width=320, height=240)
    first = camera.read()
    assert np.array_equal(camera.read(), first)  # the same person, sitting still
    scene.person = PersonView(1.0, -0.2)  # they move nearer, to the other side
    moved = camera.read()
    assert not np.array_equal(moved, first)
    scene.person = None
    empty = camera.read()
    assert np.array_equal(empty, camera.background(PAPER_ROOMS["4x4"]))
    scene.person = PersonView(1.5, 0.1)
    assert np.array_equal(camera.read(), first)  # back where they were: the same picture
    first[:] = 0  # a caller scribbling on a frame does not change the next one
    assert not np.array_equal(camera.read(), first)
