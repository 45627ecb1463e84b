"""Finding people in camera frames: OpenCV's Haar frontal-face cascade, at a bounded rate.

The robot only needs to know whether someone is in front of it, roughly how far and in which
direction, so a face detector that ships with the OpenCV wheel (opencv-python-headless 4.x;
5.x has no ``CascadeClassifier``, and YuNet/res10 need model files no wheel ships) is enough.

A look costs tens of milliseconds (about 35 ms for a 320 px wide frame on a busy x86 core,
more on a Pi), too long to repeat on every tree tick, so :meth:`HaarPersonDetector.update` looks
at most once per ``min_interval_s`` and returns the cached :class:`Detection` in between; with
``threaded=True`` (the robot) the look itself runs in a worker thread so ``update`` never
waits, and with ``threaded=False`` (simulation, a virtual clock) it runs inline so runs are
reproducible.

While nobody is there, most looks see the same empty scene, and a look at an unchanged scene
can only say "nobody" again. So after a look that found no one, ``update`` first compares a
32 x 24 grey thumbnail of the new frame with the one of that look (about 0.1 ms): when the
mean difference is below ``change_threshold`` grey levels, and the last real look is less
than ``recheck_s`` old, the answer is "nobody" without the search. Anything that changes the
picture (someone sitting down, the robot turning, the lights) brings a real look at once, a
found face is never reused, and a real look comes at least every ``recheck_s`` regardless.
On the Pi this takes the waiting robot from two face searches a second to one every few
seconds; ``recheck_s = 0`` turns it off.

The distance comes from a pinhole camera: an average face (``face_width_m`` wide) that shows
``w`` pixels wide is ``focal_px * face_width_m / w`` metres away.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Any

import numpy as np

from app.clock import Clock, MonotonicClock
from app.hardware.camera import DEFAULT_HFOV_DEG, FACE_WIDTH_M, focal_length_px
from app.hardware.errors import HardwareError
from app.hardware.interfaces import Detection, FaceBox, Frame

log = logging.getLogger(__name__)

CASCADE_FILE = "haarcascade_frontalface_default.xml"


def _load_cascade(path: str | None) -> Any:
    import cv2

    if not hasattr(cv2, "CascadeClassifier") or not hasattr(cv2, "data"):
        raise HardwareError(
            "person detector",
            f"OpenCV {cv2.__version__} has no Haar cascades (5.x dropped them)",
            "pip install 'opencv-python-headless>=4.8,<5'",
        )
    file = path if path is not None else cv2.data.haarcascades + CASCADE_FILE  # type: ignore[attr-defined]
    cascade = cv2.CascadeClassifier(file)
    if cascade.empty():
        raise HardwareError(
            "person detector",
            f"cannot load the face cascade {file}",
            "reinstall opencv-python-headless 4.x, or set the cascade path right",
        )
    return cascade


class _SharedCascade:
    """One loaded cascade file, shared by every detector of the process, behind a lock.

    Parsing the cascade's XML takes tens of milliseconds, and the simulation builds a
    detector for every session (five per ``affecta experiment`` run, a thousand in a
    100-seed repeat), so a file is loaded once per process. OpenCV does not promise that one
    ``CascadeClassifier`` may search in two threads at once, and a detector's worker thread
    and a caller of :meth:`HaarPersonDetector.detect` can do just that; the lock makes them
    take turns.
    """

    def __init__(self, cascade: Any) -> None:
        self._cascade = cascade
        self._lock = threading.Lock()

    def detect(self, gray: np.ndarray, **kwargs: Any) -> Any:
        with self._lock:
            return self._cascade.detectMultiScale(gray, **kwargs)


_shared: dict[str | None, _SharedCascade] = {}
_shared_lock = threading.Lock()


def shared_cascade(path: str | None = None) -> _SharedCascade:
    """The process's :class:`_SharedCascade` for ``path`` (None: OpenCV's frontal face),
    loaded on first use; a file that fails to load is not remembered, so a fixed one loads
    on the next try."""
    with _shared_lock:
        found = _shared.get(path)
        if found is None:
            found = _shared[path] = _SharedCascade(_load_cascade(path))
        return found


def _nested(inner: tuple[int, int, int, int], outer: tuple[int, int, int, int]) -> bool:
    """True when ``outer`` is a much larger box around ``inner``'s centre (a false positive
    the cascade sometimes fires on a head and shoulders around a face it also found)."""
    ix, iy, iw, ih = inner
    ox, oy, ow, oh = outer
    cx, cy = ix + iw / 2, iy + ih / 2
    return ow > 1.5 * iw and ox <= cx <= ox + ow and oy <= cy <= oy + oh


class HaarPersonDetector:
    """People (faces) in frames, with distance and bearing, at most once per ``min_interval_s``.

    ``frame_width``: frames wider than this are shrunk to it before the search (the cost grows
    with the area; faces narrower than ``min_face_px`` at that size are not found).
    ``scale_factor`` and ``min_neighbors`` are ``detectMultiScale``'s own knobs: a smaller
    factor searches more sizes (slower, finds more), more neighbours means fewer false faces.
    """

    def __init__(
        self,
        *,
        clock: Clock | None = None,
        frame_width: int = 320,
        min_interval_s: float = 0.2,
        min_neighbors: int = 5,
        scale_factor: float = 1.1,
        hfov_deg: float = DEFAULT_HFOV_DEG,
        face_width_m: float = FACE_WIDTH_M,
        min_face_px: int = 24,
        threaded: bool = False,
        cascade: str | None = None,
        recheck_s: float = 5.0,
        change_threshold: float = 3.0,
    ) -> None:
        if frame_width < 64:
            raise ValueError(f"frame_width must be >= 64 px, got {frame_width}")
        if min_interval_s < 0:
            raise ValueError(f"min_interval_s must be >= 0, got {min_interval_s}")
        if min_neighbors < 0:
            raise ValueError(f"min_neighbors must be >= 0, got {min_neighbors}")
        if not 1.0 < scale_factor <= 2.0:
            raise ValueError(f"scale_factor must be in (1, 2], got {scale_factor}")
        if face_width_m <= 0:
            raise ValueError(f"face_width_m must be > 0, got {face_width_m}")
        if recheck_s < 0:
            raise ValueError(f"recheck_s must be >= 0, got {recheck_s}")
        if change_threshold <= 0:
            raise ValueError(f"change_threshold must be > 0, got {change_threshold}")
        focal_length_px(frame_width, hfov_deg)  # validates hfov_deg
        self._cascade = shared_cascade(cascade)
        self._clock = clock if clock is not None else MonotonicClock()
        self.frame_width = frame_width
        self.min_interval_s = min_interval_s
        self.min_neighbors = min_neighbors
        self.scale_factor = scale_factor
        self.hfov_deg = hfov_deg
        self.face_width_m = face_width_m
        self.min_face_px = min_face_px
        self.threaded = threaded
        self.recheck_s = recheck_s
        self.change_threshold = change_threshold
        #: Looks answered "nobody" from an unchanged scene, without the search.
        self.unchanged = 0
        # the thumbnail and time of the last real look that found nobody (None: none such)
        self._empty_scene: tuple[np.ndarray, float] | None = None
        self._last = Detection(time=-math.inf)
        self._last_start = -math.inf
        #: How many looks were actually run (not served from the cache).
        self.looks = 0
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._pending: tuple[Frame, float] | None = None
        self._busy = False
        self._closed = False
        self._worker: threading.Thread | None = None

    @property
    def last(self) -> Detection:
        return self._last

    def detect(self, frame: Frame, now: float | None = None) -> Detection:
        """Look for faces in ``frame`` now (no rate limit, always inline)."""
        import cv2

        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(
                f"expected an H x W x 3 uint8 BGR frame, got {frame.shape} {frame.dtype}"
            )
        when = self._clock.now() if now is None else now
        height, width = frame.shape[:2]
        scale = min(1.0, self.frame_width / width)
        small: np.ndarray = frame
        if scale < 1.0:
            size = (self.frame_width, max(1, round(height * scale)))
            small = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
        gray = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)
        found = self._cascade.detect(
            gray,
            scaleFactor=self.scale_factor,
            minNeighbors=self.min_neighbors,
            minSize=(self.min_face_px, self.min_face_px),
        )
        boxes = [
            (round(x / scale), round(y / scale), round(w / scale), round(h / scale))
            for x, y, w, h in (tuple(int(v) for v in b) for b in found)
        ]
        boxes = [b for b in boxes if not any(_nested(o, b) for o in boxes if o is not b)]
        focal = focal_length_px(width, self.hfov_deg)
        faces = [
            FaceBox(
                x,
                y,
                w,
                h,
                distance_m=focal * self.face_width_m / w,
                bearing_rad=math.atan2(width / 2.0 - (x + w / 2.0), focal),
            )
            for x, y, w, h in boxes
        ]
        faces.sort(key=lambda f: f.distance_m)
        self.looks += 1
        return Detection(time=when, faces=tuple(faces))

    def update(self, frame: Frame | None) -> Detection:
        """Start a look at ``frame`` when one is due; return the latest finished result.

        That result may be older than this call, by as long as nobody asked: with
        ``threaded=True`` the look just started is not finished yet, and between looks the
        cache answers. Its ``time`` (when the look at its frame began) says; a caller that needs
        someone there now ignores results from before it began to wait (as
        :class:`behaviors.person.WaitForPerson` does).
        """
        now = self._clock.now()
        if frame is None or now - self._last_start < self.min_interval_s:
            return self._last
        thumb = self._thumbnail(frame) if self.recheck_s > 0 else None
        if thumb is not None and self._still_empty(thumb, now):
            self._last_start = now
            self.unchanged += 1
            self._last = Detection(time=now)
            return self._last
        if not self.threaded:
            self._last_start = now
            self._last = self.detect(frame, now)
            self._remember(thumb, self._last, now)
            return self._last
        with self._lock:
            if self._busy or self._closed:
                return self._last
            self._last_start = now
            self._pending = (frame.copy(), now)
            self._busy = True
            if self._worker is None:
                self._worker = threading.Thread(
                    target=self._work, name="person-detector", daemon=True
                )
                self._worker.start()
            self._wake.notify()
        return self._last

    def _work(self) -> None:
        while True:
            with self._lock:
                while self._pending is None and not self._closed:
                    self._wake.wait()
                if self._closed:
                    return
                assert self._pending is not None
                frame, when = self._pending
                self._pending = None
            try:
                result = self.detect(frame, when)
            except Exception:
                log.exception("person detector: a look failed")
                result = self._last
            thumb = self._thumbnail(frame) if self.recheck_s > 0 else None
            with self._lock:
                self._last = result
                self._remember(thumb, result, when)
                self._busy = False

    @staticmethod
    def _thumbnail(frame: Frame) -> np.ndarray:
        """A 32 x 24 grey picture of the frame (area-averaged, so sensor noise averages out)."""
        import cv2

        small = cv2.resize(frame, (32, 24), interpolation=cv2.INTER_AREA)
        return np.asarray(cv2.cvtColor(small, cv2.COLOR_BGR2GRAY), dtype=np.float32)

    def _still_empty(self, thumb: np.ndarray, now: float) -> bool:
        """Whether the last real look found nobody, recently, in a scene that looks the same."""
        empty = self._empty_scene
        if empty is None or now - empty[1] >= self.recheck_s:
            return False
        return float(np.mean(np.abs(thumb - empty[0]))) < self.change_threshold

    def _remember(self, thumb: np.ndarray | None, result: Detection, when: float) -> None:
        self._empty_scene = None if thumb is None or result.faces else (thumb, when)

    @property
    def busy(self) -> bool:
        """True while a threaded look is running."""
        return self._busy

    def close(self) -> None:
        """Stop the worker thread (if any); idempotent."""
        with self._lock:
            self._closed = True
            self._wake.notify_all()
        worker, self._worker = self._worker, None
        if worker is not None:
            worker.join(timeout=2.0)
