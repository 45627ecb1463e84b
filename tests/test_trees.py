"""The trees' shape, built from config alone (no robot), and their drawings."""

from __future__ import annotations

import py_trees
import pytest

from app.config import Config
from trees import MODES, create_tree, render_tree


@pytest.mark.parametrize("mode", MODES)
def test_every_tree_has_a_reactive_root_with_the_guard_first(mode):
    root = create_tree(Config(), mode)
    assert isinstance(root, py_trees.composites.Selector) and root.memory is False
    guard, task = root.children
    assert guard.name == "Safety guard"
    assert isinstance(task, py_trees.composites.Sequence) and task.memory is True
    names = [c.name for c in task.children]
    assert names[:2] == ["Measure context", "Identify context"] and names[-1] == "Finish round"


def test_train_asks_for_a_vote_after_showing_both_behaviours():
    names = [n.name for n in create_tree(Config(), "train").iterate()]
    order = ["Wait for person", "Pick candidates", "Say intro", "Perform first",
             "Perform second", "Ask which fitted", "Learn"]  # fmt: skip
    assert [names.index(n) for n in order] == sorted(names.index(n) for n in order)


def test_validate_and_explore_never_learn_votes():
    for mode in ("validate", "explore"):
        names = {n.name for n in create_tree(Config(), mode).iterate()}
        assert "Learn" not in names and "Ask which fitted" not in names
    identify = next(
        n for n in create_tree(Config(), "validate").iterate() if n.name == "Identify context"
    )
    assert identify.learn is False


@pytest.mark.parametrize("fmt", ["ascii", "unicode", "dot"])
def test_trees_draw_without_hardware(fmt):
    text = render_tree(create_tree(Config(), "train"), fmt)
    assert "Perform second" in text and "Safety guard" in text
    if fmt == "dot":
        assert text.startswith("digraph")


def test_unknown_mode_and_format_are_refused():
    with pytest.raises(ValueError, match="unknown mode 'dance'"):
        create_tree(Config(), "dance")
    with pytest.raises(ValueError, match="unknown format"):
        render_tree(create_tree(Config(), "train"), "svg")


def test_validation_at_a_node_without_votes_measures_again_instead_of_failing_every_tick(
    tmp_path, caplog
):
    """An untrained map has no best behaviour anywhere: each round must end and the robot
    measure again (one warning per round), not fail the same step on every tick."""
    import logging

    from tree_fixtures import open_runtime

    rt = open_runtime(tmp_path, "validate")
    try:
        with caplog.at_level(logging.WARNING, logger="behaviors.perform"):
            rt.run(seconds=600)
        warnings = [r for r in caplog.records if "nothing to perform" in r.getMessage()]
        measurements = rt.counts.measurements
        assert measurements >= 3  # it kept measuring
        assert 1 <= len(warnings) <= measurements  # once per round, not per tick
        assert rt.counts.interactions == 0  # and validation never learns
    finally:
        rt.close()
