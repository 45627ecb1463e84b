"""light_level against the simulated robot: brighter walls read brighter."""

from __future__ import annotations

import pytest
from affecta_light_level import LightLevel

from app.sim.room import Room
from app.testing import run_sampler


def room(value: int) -> Room:
    return Room(f"walls at V={value}", 4.0, 4.0, wall_value=value)


def test_brighter_rooms_read_brighter():
    dim, medium, bright = (run_sampler(LightLevel(), room(v))[0] for v in (60, 140, 230))
    assert dim < medium < bright


def test_readings_are_grey_levels_within_the_bounds():
    readings = run_sampler(LightLevel(), room(200), samples=3)
    assert all(0.0 <= r <= 255.0 for r in readings)
    # three samples of the same still room agree closely (only sensor noise differs)
    assert max(readings) - min(readings) < 1.0


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="frames"):
        LightLevel(frames=0)


def test_its_settings_come_from_the_config():
    from affecta_light_level import affecta_attributes

    from app.config import config_from_dict
    from app.sampling import SettingsError

    config = config_from_dict({"attributes": {"light_level": {"settings": {"frames": 5}}}})
    (sampler,) = affecta_attributes(config)
    assert (sampler.frames, sampler.interval_s) == (5, 0.1)
    typo = config_from_dict({"attributes": {"light_level": {"settings": {"frame": 5}}}})
    with pytest.raises(SettingsError, match=r"unknown setting\(s\) \['frame'\]"):
        affecta_attributes(typo)
    # a bad value is the user's to fix too, not a broken plugin
    zero = config_from_dict({"attributes": {"light_level": {"settings": {"frames": 0}}}})
    with pytest.raises(SettingsError, match="need frames >= 1"):
        affecta_attributes(zero)
