"""The robot-loop benchmark's parts: the bare trees it compares against, and its split of the
loop into the app's share and the simulated hardware's."""

from __future__ import annotations

import py_trees

from app.bench_tree import (
    REFERENCE_PLAIN_8_US,
    bare_tree_full,
    bare_tree_like,
    bench_tree,
    plain_tree,
    report,
)
from app.testing import sim_config
from trees import create_tree


def _ticked(root: py_trees.behaviour.Behaviour) -> set[str]:
    """Names of the nodes one tick of ``root`` runs (a node never ticked stays INVALID)."""
    root.tick_once()
    return {n.name for n in root.iterate() if n.status != py_trees.common.Status.INVALID}


def _app_tree():
    return create_tree(sim_config(1), "train")


def test_the_every_node_bare_tree_has_the_app_trees_size_and_ticks_all_of_it() -> None:
    app = _app_tree()
    bare = bare_tree_full(app)
    nodes = [n for n in bare.iterate()]
    assert len(nodes) == sum(1 for _ in app.iterate())
    assert _ticked(bare) == {n.name for n in nodes}
    assert bare.status == py_trees.common.Status.RUNNING


def test_the_shaped_bare_tree_runs_the_guard_and_the_first_task_leaf_only() -> None:
    app = _app_tree()
    bare = bare_tree_like(app)
    assert sum(1 for _ in bare.iterate()) == sum(1 for _ in app.iterate())
    ticked = _ticked(bare)
    assert len(ticked) < sum(1 for _ in bare.iterate()) / 2
    assert any("Safety guard" in name for name in ticked)


def test_the_benchmark_splits_the_loop_into_app_and_simulated_hardware() -> None:
    result = bench_tree(seconds=20.0, mode="explore")
    assert 200 <= result.ticks <= 201 and result.sensing == "query"  # (0.1 s steps, in float)
    assert 0 < result.hardware_us < result.loop_us  # the robot's physics and answers
    assert 0 < result.tree_us < result.app_loop_us <= result.loop_us
    # (which bare tree ticks more nodes is checked by count above, not by timing: 200 ticks of
    # each under a busy CPU can come out either way)
    assert result.bare_shape_us > 0 and result.bare_full_us > 0
    assert result.speed == result.simulated_s / result.wall_s
    assert result.cpu_speed == result.simulated_s / result.cpu_s
    assert result.reference_speed == result.cpu_speed * result.plain_8_us / REFERENCE_PLAIN_8_US
    text = report(result)
    assert "every-node bare" in text and "sensing = query" in text
    assert f"at that pace the speed would be {result.reference_speed:.0f}x" in text


def test_the_plain_tree_ticks_every_one_of_its_nodes() -> None:
    tree = plain_tree(8)
    assert sum(1 for _ in tree.iterate()) == 8
    assert len(_ticked(tree)) == 8 and tree.status == py_trees.common.Status.RUNNING


def test_the_benchmark_can_run_the_real_robots_stream() -> None:
    result = bench_tree(seconds=10.0, mode="explore", sensing="stream")
    assert result.sensing == "stream" and result.hardware_us > 0
