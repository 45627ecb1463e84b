"""affecta-light-level: how bright the room is, measured with the robot's camera.

A bright sunlit living room and a dim bedroom are different contexts even when they are the
same size and colour. This plugin offers one attribute, ``light_level``: the mean luminance of a
few camera frames, in grey levels (0 = black, 255 = white).

On the real robot, turn the camera's automatic exposure off (for a USB camera:
``v4l2-ctl -c auto_exposure=1``), or it will make every room look equally bright.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from app import hookimpl
from app.sampling import SettingsError

__version__ = "0.1.0"

#: Luminance weights of OpenCV's BGR frames (ITU-R BT.601, as cv2.COLOR_BGR2GRAY uses).
_BGR_LUMA = np.array([0.114, 0.587, 0.299])


class LightLevel:
    """Sampler: mean luminance of ``frames`` camera frames, ``interval_s`` apart."""

    name = "light_level"
    unit = "grey level"
    bounds = (0.0, 255.0)
    #: Light changes with the time of day more than a room's size does: count it for less.
    weight = 0.5
    budget_s = 10.0

    def __init__(self, frames: int = 3, interval_s: float = 0.1) -> None:
        if frames < 1 or interval_s < 0:
            raise ValueError(f"need frames >= 1 and interval_s >= 0, got {frames}, {interval_s}")
        self.frames = frames
        self.interval_s = interval_s
        self._camera: Any = None
        self._clock: Any = None
        self._levels: list[float] = []
        self._next_at = 0.0

    def start(self, robot: Any, clock: Any) -> None:
        """Begin a sample: remember the camera, forget the last sample's frames."""
        self._camera = robot.camera
        self._clock = clock
        self._levels = []
        self._next_at = clock.now()

    def poll(self) -> float | None:
        """One frame per call when it is due; the mean luminance once enough were seen."""
        now = self._clock.now()
        if now < self._next_at:
            return None
        frame = self._camera.read()
        if frame is None:
            return None  # no frame yet; the app's time budget bounds the wait
        self._levels.append(float(np.mean(frame[..., :3] @ _BGR_LUMA)))
        self._next_at = now + self.interval_s
        if len(self._levels) < self.frames:
            return None
        return sum(self._levels) / len(self._levels)

    def cancel(self) -> None:
        """Nothing runs between polls, so there is nothing to stop."""
        self._levels = []


#: The plugin's own settings, ``[attributes.light_level.settings]``, and their defaults.
SETTINGS = {"frames": 3, "interval_s": 0.1}


@hookimpl
def affecta_attributes(config: Any) -> list[LightLevel]:
    """The plugin's one attribute, with its settings from the config (a bad one is an error
    the app shows as this plugin's, and the attribute is left out)."""
    section = config.attributes.get("light_level")
    settings = dict(section.settings) if section is not None else {}
    unknown = sorted(set(settings) - set(SETTINGS))
    if unknown:  # (SettingsError: the app says it as a config error, not a broken plugin)
        raise SettingsError(
            "light_level", f"unknown setting(s) {unknown}; the settings are {sorted(SETTINGS)}"
        )
    try:
        return [LightLevel(**{**SETTINGS, **settings})]
    except (TypeError, ValueError) as exc:  # a bad value ("frames = 0"): the user's to fix
        raise SettingsError("light_level", str(exc)) from None
