"""The person detector finds real faces, the simulated person, and nothing on bare walls."""

from __future__ import annotations

import math
import time
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.clock import MonotonicClock, VirtualClock
from app.hardware.camera import PersonView, SimCamera, face_photo
from app.hardware.interfaces import PersonDetector
from app.hardware.person import HaarPersonDetector
from app.sim.room import PAPER_ROOMS, Room


def astronaut() -> np.ndarray:
    data = resources.files("app").joinpath("data", "astronaut.jpg").read_bytes()
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    return np.asarray(image, np.uint8)


@pytest.fixture
def detector() -> HaarPersonDetector:
    return HaarPersonDetector(clock=VirtualClock(), frame_width=640, min_interval_s=0)


def test_finds_the_face_in_the_full_photograph(detector: HaarPersonDetector) -> None:
    result = detector.detect(astronaut())
    assert len(result.faces) == 1
    face = result.faces[0]
    # Eileen Collins' face is in the upper middle of the 512 x 512 portrait.
    cx, cy = face.x + face.w / 2, face.y + face.h / 2
    assert 190 < cx < 260 and 80 < cy < 150
    assert 70 < face.w < 130


def test_finds_the_face_in_the_bundled_crop(detector: HaarPersonDetector) -> None:
    result = detector.detect(face_photo())
    assert result.present and len(result.faces) == 1


@pytest.mark.parametrize("label", sorted(PAPER_ROOMS))
@pytest.mark.parametrize(
    ("distance", "bearing"), [(0.7, 0.0), (1.0, 0.25), (1.5, -0.2), (2.0, 0.0)]
)
def test_finds_the_simulated_person_and_estimates_where(
    label: str, distance: float, bearing: float
) -> None:
    camera = SimCamera(PAPER_ROOMS[label], VirtualClock(), seed=11)
    camera.scene.person = PersonView(distance, bearing)
    result = HaarPersonDetector(clock=VirtualClock(), frame_width=640).detect(camera.read())
    assert len(result.faces) == 1, result.faces
    face = result.nearest
    assert face is not None
    assert face.distance_m == pytest.approx(distance, rel=0.2)
    assert face.bearing_rad == pytest.approx(bearing, abs=0.05)


def test_the_default_small_frame_still_sees_a_person_at_a_metre_and_a_half() -> None:
    camera = SimCamera(PAPER_ROOMS["6x5"], VirtualClock(), seed=2)
    camera.scene.person = PersonView(1.5)
    result = HaarPersonDetector(clock=VirtualClock()).detect(camera.read())  # 320 px wide
    assert result.present
    assert result.faces[0].distance_m == pytest.approx(1.5, rel=0.25)


def test_processing_width_trades_range_for_speed() -> None:
    camera = SimCamera(PAPER_ROOMS["6x5"], VirtualClock(), seed=4)
    camera.scene.person = PersonView(3.0)
    frame = camera.read()
    assert HaarPersonDetector(frame_width=640).detect(frame).present
    assert not HaarPersonDetector(frame_width=160).detect(frame).present


@pytest.mark.parametrize("label", sorted(PAPER_ROOMS))
def test_no_one_on_bare_walls(label: str) -> None:
    camera = SimCamera(PAPER_ROOMS[label], VirtualClock(), seed=5)
    detector = HaarPersonDetector(frame_width=640)
    for _ in range(3):
        assert detector.detect(camera.read()).faces == ()


def test_no_one_in_noise_or_in_a_dark_room() -> None:
    rng = np.random.default_rng(0)
    detector = HaarPersonDetector(frame_width=640)
    noise = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    assert not detector.detect(noise).present
    dark = SimCamera(Room("dark", 3, 3, wall_value=30), VirtualClock(), seed=1).read()
    assert not detector.detect(dark).present


def test_update_is_rate_limited_and_serves_the_cache() -> None:
    clock = VirtualClock()
    camera = SimCamera(PAPER_ROOMS["4x4"], clock, seed=1)
    camera.scene.person = PersonView(1.0)
    detector = HaarPersonDetector(clock=clock, min_interval_s=0.5)
    assert isinstance(detector, PersonDetector)
    first = detector.update(camera.read())
    assert first.present and detector.looks == 1
    camera.scene.person = None
    clock.advance(0.3)
    assert detector.update(camera.read()) is first and detector.looks == 1
    clock.advance(0.3)
    second = detector.update(camera.read())
    assert not second.present and detector.looks == 2 and second.time == pytest.approx(0.6)
    assert detector.update(None) is second


def test_threaded_update_never_waits_for_the_look() -> None:
    camera = SimCamera(PAPER_ROOMS["4x4"], VirtualClock(), seed=1)
    camera.scene.person = PersonView(1.0)
    frame = camera.read()
    detector = HaarPersonDetector(
        clock=MonotonicClock(), frame_width=640, threaded=True, min_interval_s=0
    )
    try:
        start = time.perf_counter()
        first = detector.update(frame)
        took = time.perf_counter() - start
        assert not first.present  # nothing finished yet: the look runs in the worker
        assert took < 0.05  # a look at 640 px takes ~100 ms: update() did not run it
        deadline = time.monotonic() + 5
        while not detector.last.present:
            assert time.monotonic() < deadline
            time.sleep(0.005)
            detector.update(frame)
    finally:
        detector.close()
    assert detector.last.faces[0].distance_m == pytest.approx(1.0, rel=0.2)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"frame_width": 10}, "frame_width must be >= 64"),
        ({"scale_factor": 1.0}, r"scale_factor must be in \(1, 2\]"),
        ({"min_interval_s": -1}, "min_interval_s must be >= 0"),
        ({"hfov_deg": 0.0}, "hfov_deg must be in 1..179"),
        ({"recheck_s": -1.0}, "recheck_s must be >= 0"),
        ({"change_threshold": 0.0}, "change_threshold must be > 0"),
    ],
)
def test_bad_settings_are_refused(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        HaarPersonDetector(**kwargs)  # type: ignore[arg-type]


def test_wrong_frame_shape_is_refused(detector: HaarPersonDetector) -> None:
    with pytest.raises(ValueError, match="H x W x 3 uint8"):
        detector.detect(np.zeros((10, 10), np.uint8))


def test_bearing_sign_convention(detector: HaarPersonDetector) -> None:
    # The crop pasted in the left half of a wide frame is to the robot's left: bearing > 0.
    frame = np.full((240, 640, 3), 200, np.uint8)
    photo = face_photo()
    frame[20 : 20 + photo.shape[0], 40 : 40 + photo.shape[1]] = photo
    face = detector.detect(frame).nearest
    assert face is not None and face.bearing_rad > math.radians(10)


def _watch(detector: HaarPersonDetector, camera: SimCamera, clock: VirtualClock, seconds: float,
           every: float = 0.5) -> list[bool]:  # fmt: skip
    """Look every ``every`` seconds for ``seconds``; whether each look saw someone."""
    seen = []
    end = clock.now() + seconds
    while clock.now() < end - 1e-9:
        seen.append(detector.update(camera.read()).present)
        clock.advance(every)
    return seen


def test_an_unchanged_empty_scene_is_searched_only_every_recheck_seconds() -> None:
    clock = VirtualClock()
    camera = SimCamera(PAPER_ROOMS["6x5"], clock, seed=2)  # sensor noise on: no two frames alike
    detector = HaarPersonDetector(clock=clock, frame_width=400, recheck_s=5.0)
    seen = _watch(detector, camera, clock, 20.0)
    assert len(seen) == 40 and not any(seen)
    assert detector.looks == 4  # at 0, 5, 10 and 15 s: the rest were the same empty room
    assert detector.unchanged == 36


def test_someone_who_sits_down_is_found_at_the_next_look_not_the_next_recheck() -> None:
    clock = VirtualClock()
    camera = SimCamera(PAPER_ROOMS["6x5"], clock, seed=3)
    detector = HaarPersonDetector(clock=clock, frame_width=400, recheck_s=30.0)
    assert not any(_watch(detector, camera, clock, 3.0))
    looks = detector.looks
    for distance, bearing in ((1.0, 0.0), (1.5, -0.3), (2.0, 0.3)):
        camera.scene.person = PersonView(distance, bearing)
        assert detector.update(camera.read()).present, (distance, bearing)
        camera.scene.person = None
        clock.advance(0.5)
        detector.update(camera.read())  # they left: a changed scene again, searched
        clock.advance(0.5)
    assert detector.looks == looks + 6


def test_a_changed_scene_and_a_present_person_are_always_searched() -> None:
    clock = VirtualClock()
    camera = SimCamera(PAPER_ROOMS["6x5"], clock, seed=4)
    detector = HaarPersonDetector(clock=clock, frame_width=400, recheck_s=60.0)
    detector.update(camera.read())
    clock.advance(0.5)
    camera.room = PAPER_ROOMS["2x3"]  # another wall colour: the robot turned, say
    detector.update(camera.read())
    assert detector.looks == 2
    clock.advance(0.5)
    camera.scene.person = PersonView(1.2)
    seen = _watch(detector, camera, clock, 5.0)
    assert all(seen) and detector.looks == 2 + len(seen)  # a found face is never reused


def test_recheck_zero_searches_every_look() -> None:
    clock = VirtualClock()
    camera = SimCamera(PAPER_ROOMS["6x5"], clock, seed=5)
    detector = HaarPersonDetector(clock=clock, frame_width=400, recheck_s=0.0)
    _watch(detector, camera, clock, 5.0)
    assert detector.looks == 10 and detector.unchanged == 0


def test_detectors_of_one_process_load_the_cascade_file_once(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import app.hardware.person as person

    loads: list[str | None] = []
    real_load = person._load_cascade

    def counting_load(path: str | None) -> object:
        loads.append(path)
        return real_load(path)

    monkeypatch.setattr(person, "_shared", {})
    monkeypatch.setattr(person, "_load_cascade", counting_load)
    frame = SimCamera(PAPER_ROOMS["4x4"], VirtualClock(), seed=1)
    frame.scene.person = PersonView(1.0)
    image = frame.read()
    first = HaarPersonDetector(clock=VirtualClock(), min_interval_s=0)
    second = HaarPersonDetector(clock=VirtualClock(), min_interval_s=0)
    assert loads == [None]
    assert first.detect(image).faces == second.detect(image).faces
    assert first.detect(image).present


def test_a_cascade_that_fails_to_load_is_tried_again(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import app.hardware.person as person
    from app.hardware.errors import HardwareError

    monkeypatch.setattr(person, "_shared", {})
    missing = str(tmp_path / "nothing.xml")
    for _ in range(2):
        with pytest.raises(HardwareError, match="cannot load the face cascade"):
            HaarPersonDetector(clock=VirtualClock(), cascade=missing)
    assert person._shared == {}


def test_two_threads_never_search_with_one_cascade_at_once(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import threading

    import app.hardware.person as person

    inside = 0
    most = 0
    calls = 0
    count = threading.Lock()

    class Recording:
        """A cascade that notes how many threads are inside ``detectMultiScale``."""

        def detectMultiScale(self, gray: np.ndarray, **kwargs: object) -> tuple[()]:
            nonlocal inside, most, calls
            with count:
                calls += 1
                inside += 1
                most = max(most, inside)
            time.sleep(0.01)
            with count:
                inside -= 1
            return ()

    monkeypatch.setattr(person, "_shared", {None: person._SharedCascade(Recording())})
    detector = HaarPersonDetector(clock=VirtualClock(), min_interval_s=0)
    image = np.zeros((240, 320, 3), np.uint8)
    threads = [
        threading.Thread(target=lambda: [detector.detect(image) for _ in range(5)])
        for _ in range(3)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert calls == 15
    assert most == 1
