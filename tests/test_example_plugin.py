"""The example plugin in examples/affecta-light-level, installed with pip like any plugin.

It is installed into a temporary target directory (not into the shared venv) and found
through that directory's ``.dist-info`` entry points, exactly as pip leaves an installed
distribution; ``affecta plugins --json`` runs as a real subprocess with autoload on.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.clock import VirtualClock
from app.config import config_from_dict
from app.map_attributes import new_map_factory
from app.memory import Memory
from app.plugins import load_plugins
from app.sampling import SampleRun
from app.sim.room import Room
from app.store import DB_NAME, Store
from app.testing import simulated_robot

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "affecta-light-level"


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """``pip install --no-deps --target SITE`` of a copy of the example (the checkout stays
    clean of build/ and .egg-info)."""
    work = tmp_path_factory.mktemp("example")
    source = work / "src"
    shutil.copytree(
        EXAMPLE, source, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__")
    )
    target = work / "site"
    result = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target),
         str(source)],
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert (target / "affecta_light_level-0.1.0.dist-info" / "entry_points.txt").is_file()
    return target


def affecta(site: Path, *args: str, autoload: bool = True) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["AFFECTA_DISABLE_PLUGIN_AUTOLOAD"] = "0" if autoload else "1"
    return subprocess.run(
        [sys.executable, "-m", "app", *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=120,
    )


def test_the_installed_example_appears_in_affecta_plugins_json(site):
    result = affecta(site, "plugins", "--json")
    assert result.returncode == 0, result.stderr
    plugins = {p["name"]: p for p in json.loads(result.stdout)}
    light = plugins["light_level"]
    assert (light["source"], light["version"], light["loaded"]) == (
        "affecta-light-level",
        "0.1.0",
        True,
    )
    (attribute,) = light["attributes"]
    assert attribute == {
        "name": "light_level",
        "unit": "grey level",
        "bounds": [0.0, 255.0],
        "weight": 0.5,
        "enabled": True,
        "budget_s": 10.0,
        "dimensions": ["light_level"],
    }
    assert {"time_of_drive", "audio_level", "room_colour"} <= set(plugins)


def test_the_examples_readings_reach_the_context_map(site, tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(site))
    config = config_from_dict({"map": {"seed": 4}, "robot": {"sim": {"seed": 4}}})
    plugins = load_plugins(config, autoload=True)
    assert plugins.attributes["light_level"].plugin == "light_level"
    assert "light_level" in plugins.dimensions
    i = plugins.dimensions.index("light_level")

    state = tmp_path / "state"
    state.mkdir()
    store = Store.open(state / DB_NAME)
    run_id = store.start_run(mode="sim", config={})
    memory = Memory.open(
        store, new_map_factory=new_map_factory(config, plugins), run_id=run_id, clock=VirtualClock()
    )
    room = Room("bright room", 4.0, 4.0, wall_value=230)
    with simulated_robot(room, seed=4) as robot:
        run = SampleRun(plugins.enabled, robot, robot.clock)
        while (sample := run.poll()) is None:
            robot.clock.advance(0.05)
            robot.poll()
    assert sample.complete, sample.faults
    level = sample.raw["light_level"]
    assert level is not None and 150 < level < 255  # light walls, a darker floor
    assert sample.vector[i] == pytest.approx(level / 255.0)

    before = memory.map.vectors.copy()
    node = memory.observe(sample.raw, sample.vector, learn=True, mode="sim", room=room.name)
    after = memory.map.vectors
    # the winner moved half way (learning rate 0.5) toward the measured light level
    expected = before[node][i] + 0.5 * (sample.vector[i] - before[node][i])
    assert after[node][i] == pytest.approx(expected)
    (stored,) = store.measurements()
    assert stored.raw["light_level"] == pytest.approx(level)
    assert np.allclose(stored.vector, sample.vector)
    memory.close()


def test_the_examples_own_tests_pass_against_the_installed_plugin(site):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(site)
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"],
        capture_output=True,
        text=True,
        env=env,
        cwd=EXAMPLE,
        timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    tests = sum(t.read_text().count("\ndef test_") for t in (EXAMPLE / "tests").glob("test_*.py"))
    assert f"{tests} passed" in result.stdout  # every one ran: none skipped or uncollected


def test_a_bad_setting_value_is_a_config_error_not_a_missing_attribute(site, tmp_path):
    config = tmp_path / "robot.toml"
    config.write_text("[attributes.light_level.settings]\nframes = 0\n")
    result = affecta(site, "--config", str(config), "plugins")
    assert result.returncode == 2, result.stderr
    assert "attributes.light_level.settings: plugin light_level: need frames >= 1" in result.stderr
