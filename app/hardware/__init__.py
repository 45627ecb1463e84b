"""The robot's hardware: one small interface per device, a real and a simulated backend each.

Start here: :func:`build_robot` turns the config into a :class:`Robot` holding the drive base
(:class:`~app.hardware.roomba.Roomba`), voice, camera, person detector, microphone, antenna
and face; :mod:`app.hardware.interfaces` says what each device promises; docs/hardware.md
says how to wire the real ones.
"""

from __future__ import annotations

from app.hardware.errors import HardwareError, MotionRefused
from app.hardware.robot import Robot, SimHandles, build_robot

__all__ = ["HardwareError", "MotionRefused", "Robot", "SimHandles", "build_robot"]
