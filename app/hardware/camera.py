"""Camera: the latest frame from OpenCV on the robot, rendered frames of the room in simulation.

``read()`` never waits for the next frame. The real backend runs a grabber thread around
``cv2.VideoCapture`` (an index like ``0`` for ``/dev/video0``, or any URL/file OpenCV opens) and
hands out the latest frame; when the camera stops delivering, ``read()`` returns None,
``healthy`` turns False, the error is logged once, and the grabber tries to reopen it.

The simulated backend renders what the robot would see: a wall in the room's colour (shaded,
with sensor noise) above a floor band, and, when the :class:`SimScene` says a person is there,
a real photograph of a face on a body, scaled by the person's distance so that the real face
detector (:mod:`app.hardware.person`) finds it and estimates that distance back.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any

import numpy as np

from app.clock import Clock, MonotonicClock
from app.hardware.errors import HardwareError
from app.hardware.interfaces import Frame
from app.sim.room import Room

log = logging.getLogger(__name__)

#: The Raspberry Pi Camera Module v2's horizontal field of view, degrees.
DEFAULT_HFOV_DEG = 62.2
#: An adult face's width as a Haar frontal-face box frames it (cheek to cheek), metres.
FACE_WIDTH_M = 0.16
#: The face photograph shipped in ``app/data`` (public domain, see LICENSE-images.md).
FACE_PHOTO = "face_astronaut.png"
#: Width of the face in that photograph as the Haar detector boxes it, pixels (measured:
#: ``detectMultiScale`` returns a 98 px box at x=31, y=54 in the 160 x 190 photo).
FACE_PHOTO_FACE_WIDTH_PX = 98.0
FACE_PHOTO_FACE_CENTRE = (80.0, 103.0)


def focal_length_px(width_px: int, hfov_deg: float) -> float:
    """A pinhole camera's focal length in pixels from its width and horizontal field of view."""
    if not 1.0 <= hfov_deg <= 179.0:
        raise ValueError(f"hfov_deg must be in 1..179 degrees, got {hfov_deg}")
    return (width_px / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)


def hsv_to_bgr(hue: int, saturation: int, value: int) -> tuple[int, int, int]:
    """One OpenCV HSV colour (H 0..179, S and V 0..255) as a BGR triple."""
    import cv2

    pixel = np.array([[[hue, saturation, value]]], dtype=np.uint8)
    b, g, r = cv2.cvtColor(pixel, cv2.COLOR_HSV2BGR)[0, 0]
    return int(b), int(g), int(r)


@lru_cache(maxsize=1)
def face_photo() -> Frame:
    """The bundled face photograph (BGR, 160 x 190), read once."""
    import cv2

    data = resources.files("app").joinpath("data", FACE_PHOTO).read_bytes()
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise RuntimeError(f"app/data/{FACE_PHOTO} is not a readable image")
    return np.asarray(image, dtype=np.uint8)


# --------------------------------------------------------------------------------------------
# Simulated camera


@dataclass(frozen=True)
class PersonView:
    """A person in front of the simulated camera.

    ``distance_m`` from the camera to their face; ``bearing_rad`` off the optical axis,
    positive to the left; ``shirt_bgr`` the colour of their clothes.
    """

    distance_m: float
    bearing_rad: float = 0.0
    shirt_bgr: tuple[int, int, int] = (140, 70, 40)

    def __post_init__(self) -> None:
        if not 0.2 <= self.distance_m <= 20.0:
            raise ValueError(f"a person's distance must be 0.2..20 m, got {self.distance_m}")
        if not abs(self.bearing_rad) < math.pi / 2:
            raise ValueError(
                f"a visible person's bearing must be within ±pi/2, got {self.bearing_rad}"
            )


class SimScene:
    """What the simulated camera sees besides the walls; the world model sets it.

    Set :attr:`person` (a :class:`PersonView` or None), or give a ``provider`` called with the
    clock's time that returns one (for people who walk in and out on a schedule).
    """

    def __init__(
        self,
        person: PersonView | None = None,
        provider: Callable[[float], PersonView | None] | None = None,
    ) -> None:
        self.person = person
        self.provider = provider

    def person_at(self, now: float) -> PersonView | None:
        """The person in view at time ``now``, if any."""
        return self.provider(now) if self.provider is not None else self.person


#: The floor the simulated robot stands on (OpenCV HSV): a dull, light grey-brown.
FLOOR_HSV = (15, 35, 115)
#: Share of the frame's height below the wall/floor line.
FLOOR_SHARE = 0.28
_NOISE_MARGIN = 64


class SimCamera:
    """Renders frames of the simulated room (and of a person, when the scene has one).

    Frames are ``height`` x ``width`` x 3 uint8 BGR, like OpenCV's; the noise is drawn from a
    seeded generator, so a seeded run renders the same frames.
    """

    def __init__(
        self,
        room: Room,
        clock: Clock,
        *,
        scene: SimScene | None = None,
        width: int = 640,
        height: int = 480,
        hfov_deg: float = DEFAULT_HFOV_DEG,
        noise: float = 3.0,
        seed: int | None = None,
    ) -> None:
        if not (16 <= width <= 4096 and 16 <= height <= 4096):
            raise ValueError(f"frame size must be 16..4096 px a side, got {width}x{height}")
        self.focal_px = focal_length_px(width, hfov_deg)
        self.room = room
        self.scene = scene if scene is not None else SimScene()
        self.width = width
        self.height = height
        self._hfov = hfov_deg
        self._clock = clock
        self._noise = noise
        self._rng = np.random.default_rng(seed)
        self._open = False
        self._backgrounds: dict[Room, Frame] = {}
        self._noise_bank: np.ndarray | None = None
        self._scene: tuple[tuple[Room, PersonView | None], Frame] | None = None
        #: How many frames were rendered.
        self.frames = 0

    @property
    def hfov_deg(self) -> float:
        return self._hfov

    @property
    def healthy(self) -> bool:
        return True

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    def read(self) -> Frame:
        import cv2

        frame = self.scene_image(self.room, self.scene.person_at(self._clock.now())).copy()
        if self._noise > 0:
            raised, lowered = self._noise_field()
            cv2.add(frame, raised, dst=frame)  # saturating uint8 arithmetic: the clip is free
            cv2.subtract(frame, lowered, dst=frame)
        self.frames += 1
        return frame

    def _noise_field(self) -> tuple[np.ndarray, np.ndarray]:
        """Sensor noise for one frame: a random window of one pre-drawn Gaussian field, as
        its positive and its negative part (uint8, one of them 0 at every pixel).

        Drawing fresh Gaussian noise for every pixel costs more than the rest of the frame;
        a shifted window of a larger field is as good for a detector and ten times cheaper.
        Added and then subtracted with saturation, the two parts give exactly the rounded
        ``clip(frame + noise, 0, 255)``, without a float copy of the frame.
        """
        if self._noise_bank is None:
            shape = (self.height + _NOISE_MARGIN, self.width + _NOISE_MARGIN, 3)
            field = np.rint(self._rng.standard_normal(shape, dtype=np.float32) * self._noise)
            field = np.clip(field, -255, 255)
            self._noise_bank = np.stack(
                [np.maximum(field, 0).astype(np.uint8), np.maximum(-field, 0).astype(np.uint8)]
            )
        dy, dx = self._rng.integers(0, _NOISE_MARGIN, size=2)
        window = self._noise_bank[:, dy : dy + self.height, dx : dx + self.width]
        return window[0], window[1]

    def scene_image(self, room: Room, person: PersonView | None) -> Frame:
        """The noiseless frame of ``room`` with ``person`` in it (the last one is cached: a
        participant sits still for minutes, so only the sensor noise changes per frame).
        Callers must not modify it."""
        key = (room, person)
        cached = self._scene
        if cached is not None and cached[0] == key:
            return cached[1]
        image = self.background(room)
        if person is not None:
            image = image.copy()
            self._draw_person(image, person)
        self._scene = (key, image)
        return image

    def background(self, room: Room) -> Frame:
        """The room's noiseless wall and floor (cached per room)."""
        cached = self._backgrounds.get(room)
        if cached is None:
            cached = self._render_background(room)
            self._backgrounds[room] = cached
        return cached

    def _render_background(self, room: Room) -> Frame:
        h, w = self.height, self.width
        floor_top = round(h * (1 - FLOOR_SHARE))
        wall = np.array(
            hsv_to_bgr(room.wall_hue, room.wall_saturation, room.wall_value), np.float32
        )
        floor = np.array(hsv_to_bgr(*FLOOR_HSV), np.float32)
        # Light falls from above and the lens vignettes: brightness 0.78..1.0 over the frame.
        ys = np.linspace(-1.0, 1.0, h, dtype=np.float32)[:, None]
        xs = np.linspace(-1.0, 1.0, w, dtype=np.float32)[None, :]
        shade = 1.0 - 0.12 * (xs**2) - 0.10 * ((ys + 0.3) ** 2)
        image = np.empty((h, w, 3), np.float32)
        image[:floor_top] = wall
        image[floor_top:] = floor
        image *= shade[..., None]
        # A skirting board, darker than the wall, where wall meets floor.
        board = max(2, h // 60)
        image[floor_top - board : floor_top] *= 0.6
        return np.clip(image, 0, 255).astype(np.uint8)

    def _draw_person(self, frame: np.ndarray, person: PersonView) -> None:
        import cv2

        photo = face_photo()
        px_per_m = self.focal_px / person.distance_m
        scale = px_per_m * FACE_WIDTH_M / FACE_PHOTO_FACE_WIDTH_PX
        cx = self.width / 2.0 - self.focal_px * math.tan(person.bearing_rad)
        cy = self.height * 0.38
        # Body: shoulders about 0.45 m wide, from the chin to the bottom of the frame.
        shoulders = 0.45 * px_per_m
        chin = cy + 0.12 * px_per_m
        cv2.ellipse(
            frame,
            (round(cx), round(chin + 0.55 * px_per_m)),
            (max(1, round(shoulders / 2)), max(1, round(0.55 * px_per_m))),
            0,
            0,
            360,
            tuple(float(c) for c in person.shirt_bgr),
            thickness=-1,
        )
        # Head: the photograph, its face centred on (cx, cy), blended in through a soft oval.
        size = (max(1, round(photo.shape[1] * scale)), max(1, round(photo.shape[0] * scale)))
        interpolation = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
        head = cv2.resize(photo, size, interpolation=interpolation).astype(np.float32)
        alpha = _oval_mask(size[1], size[0])
        x0 = round(cx - FACE_PHOTO_FACE_CENTRE[0] * scale)
        y0 = round(cy - FACE_PHOTO_FACE_CENTRE[1] * scale)
        _blend(frame, head, alpha, x0, y0)


@lru_cache(maxsize=32)
def _oval_mask(h: int, w: int) -> np.ndarray:
    """A soft-edged oval covering the head and neck of the photograph, 0..1."""
    import cv2

    mask = np.zeros((h, w), np.float32)
    cv2.ellipse(
        mask,
        (round(w * 0.5), round(h * 0.5)),
        (max(1, round(w * 0.46)), max(1, round(h * 0.49))),
        0,
        0,
        360,
        1.0,
        thickness=-1,
    )
    k = max(3, (min(h, w) // 12) | 1)
    blurred: np.ndarray = cv2.GaussianBlur(mask, (k, k), 0)
    return blurred


def _blend(frame: np.ndarray, image: np.ndarray, alpha: np.ndarray, x0: int, y0: int) -> None:
    """Alpha-blend ``image`` onto ``frame`` (uint8) with its top-left at (x0, y0), clipped to
    the frame; the arithmetic is in float over the overlap only."""
    h, w = image.shape[:2]
    fx0, fy0 = max(0, x0), max(0, y0)
    fx1, fy1 = min(frame.shape[1], x0 + w), min(frame.shape[0], y0 + h)
    if fx0 >= fx1 or fy0 >= fy1:
        return
    sub = image[fy0 - y0 : fy1 - y0, fx0 - x0 : fx1 - x0]
    a = alpha[fy0 - y0 : fy1 - y0, fx0 - x0 : fx1 - x0, None]
    region = frame[fy0:fy1, fx0:fx1]
    blended = region * (1 - a) + sub * a
    np.clip(np.rint(blended), 0, 255, out=blended)
    region[:] = blended.astype(np.uint8)


# --------------------------------------------------------------------------------------------
# OpenCV camera


def _camera_fix(source: int | str) -> str:
    if isinstance(source, int):
        return (
            f"plug in the camera and check `ls /dev/video*` "
            f"(index {source} is /dev/video{source}); "
            "add the user to group video (`sudo usermod -aG video $USER`, then log in again); "
            "or set camera.device to another index or a stream URL"
        )
    return "check that the URL or file is right and the stream is running (set camera.device)"


class OpenCVCamera:
    """A ``cv2.VideoCapture`` with a grabber thread; ``read()`` returns the latest frame.

    ``source`` is a device index or anything OpenCV opens (a URL, a video file). A frame older
    than ``stale_s`` counts as none. After ``max_failures`` failed grabs in a row the camera is
    unhealthy: the error is logged, and the grabber retries opening it every ``reopen_s``.
    """

    def __init__(
        self,
        source: int | str = 0,
        *,
        width: int = 640,
        height: int = 480,
        fps: float = 15.0,
        hfov_deg: float = DEFAULT_HFOV_DEG,
        stale_s: float = 2.0,
        reopen_s: float = 2.0,
        max_failures: int = 5,
        clock: Clock | None = None,
    ) -> None:
        focal_length_px(width, hfov_deg)  # validates hfov_deg
        self.source = source
        self.width = width
        self.height = height
        self.fps = fps
        self._hfov = hfov_deg
        self.stale_s = stale_s
        self.reopen_s = reopen_s
        self.max_failures = max_failures
        self._clock = clock if clock is not None else MonotonicClock()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cap: Any = None
        self._latest: Frame | None = None
        self._latest_at = -math.inf
        self._healthy = False
        #: Frames grabbed since :meth:`open`.
        self.frames = 0

    @property
    def hfov_deg(self) -> float:
        return self._hfov

    @property
    def healthy(self) -> bool:
        return self._healthy

    def open(self) -> None:
        if self._thread is not None:
            return
        self._cap = self._open_capture()
        if self._cap is None:
            raise HardwareError("camera", f"no camera at {self.source!r}", _camera_fix(self.source))
        self._healthy = True
        self._stop.clear()
        self._thread = threading.Thread(target=self._grab_loop, name="camera-grabber", daemon=True)
        self._thread.start()

    def _open_capture(self) -> Any:
        import cv2

        cap = cv2.VideoCapture(self.source)
        if not cap.isOpened():
            cap.release()
            return None
        if isinstance(self.source, int):
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            cap.set(cv2.CAP_PROP_FPS, self.fps)
            # Keep OpenCV's own queue short so "latest" really is the latest.
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        return cap

    def read(self) -> Frame | None:
        with self._lock:
            if not self._healthy or self._latest is None:
                return None
            if self._clock.now() - self._latest_at > self.stale_s:
                return None
            return self._latest

    def close(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=2.0)
        with self._lock:
            self._healthy = False
            self._latest = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _grab_loop(self) -> None:
        failures = 0
        while not self._stop.is_set():
            if self._cap is None:
                if self._stop.wait(self.reopen_s):
                    return
                self._cap = self._open_capture()
                if self._cap is not None:
                    log.info("camera %r is back", self.source)
                    failures = 0
                continue
            ok, frame = self._cap.read()
            if ok and frame is not None and frame.ndim == 3:
                with self._lock:
                    self._latest = np.ascontiguousarray(frame, dtype=np.uint8)
                    self._latest_at = self._clock.now()
                    self._healthy = True
                self.frames += 1
                failures = 0
                continue
            failures += 1
            if failures >= self.max_failures:
                if self._healthy:
                    log.error(
                        "camera %r stopped delivering frames; retrying every %.0f s (%s)",
                        self.source,
                        self.reopen_s,
                        _camera_fix(self.source),
                    )
                with self._lock:
                    self._healthy = False
                    self._latest = None
                self._cap.release()
                self._cap = None
            elif self._stop.wait(0.05):
                return
