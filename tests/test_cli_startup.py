"""The command line starts without importing what only some commands use.

Every ``affecta`` invocation builds the whole parser; a command module that imports the
runtime, py_trees, OpenCV or pluggy at its top makes every other command pay for it (on a
Raspberry Pi, about a second). These tests run a fresh interpreter and look at what it loaded.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from app.config import STRATEGY_NAMES, LearningConfig
from app.learning import STRATEGIES
from app.modes import MODES, TREE_FORMATS

#: Modules that the light commands must not load (numpy they may: the store needs it).
HEAVY = ("py_trees", "pluggy", "cv2", "matplotlib", "serial", "app.runtime", "trees.factory")


def loaded_after(argv: list[str], tmp_path) -> dict[str, bool]:
    code = (
        "import sys, json\n"
        "from app.cli import main\n"
        "try:\n"
        f"    main({argv!r})\n"
        "except SystemExit:\n"
        "    pass\n"
        f"print(json.dumps({{m: m in sys.modules for m in {list(HEAVY)!r}}}))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
        env={"PATH": "/usr/bin:/bin", "AFFECTA_STATE_DIR": str(tmp_path / "state")},
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    "argv",
    [["--help"], ["status"], ["tree", "--help"], ["simulate", "--help"], ["stats", "--help"]],
)
def test_light_commands_import_none_of_the_heavy_modules(argv, tmp_path):
    loaded = loaded_after(argv, tmp_path)
    assert [m for m, yes in loaded.items() if yes] == []


def test_drawing_a_tree_does_load_py_trees(tmp_path):
    """(The check above can see an import: here is one it must see.)"""
    assert loaded_after(["tree"], tmp_path)["py_trees"]


def test_the_names_the_command_line_offers_are_the_ones_the_code_knows():
    assert set(STRATEGY_NAMES) == set(STRATEGIES)
    assert LearningConfig().strategy in STRATEGY_NAMES
    from trees.factory import FORMATS
    from trees.factory import MODES as TREE_MODES

    assert MODES == TREE_MODES and TREE_FORMATS == FORMATS
