"""The changed tree against the simulated robot: the whole app, ticked in virtual time."""

from __future__ import annotations

import pytest
from affecta_pause import PAUSE_S

from app.runtime import read_transitions
from app.testing import open_runtime, quick_config, run_until, statuses, tip_name
from trees import build_tree, render_tree

PAUSED = quick_config(tree={"factory": "affecta_pause:create_tree"})


def test_only_the_train_tree_pauses_between_the_behaviours():
    drawn = render_tree(build_tree(PAUSED, "train"))
    assert (
        drawn.index("Perform first") < drawn.index("Pause between") < drawn.index("Perform second")
    )
    assert "Pause between" not in render_tree(build_tree(PAUSED, "validate"))


def test_the_robot_stands_still_for_the_pause_then_shows_the_second_and_learns(tmp_path):
    rt = open_runtime(tmp_path, "train", config=PAUSED)
    try:
        run_until(rt, "the pause", lambda r: tip_name(r) == "Pause between")
        started = rt.now
        while tip_name(rt) == "Pause between":
            assert rt.robot.sim.roomba.wheel_velocities == (0, 0)
            rt.step()
        assert rt.now - started == pytest.approx(PAUSE_S, abs=2 * rt.tick_s)
        assert statuses(rt)["Perform second"] == "RUNNING"
        run_until(rt, "the vote", lambda r: r.counts.interactions >= 1)
        (interaction,) = rt.memory.store.interactions()
        assert interaction.winner in interaction.shown
    finally:
        rt.close()
    log = list(read_transitions(tmp_path))
    order = [t.node for t in log if t.new == "SUCCESS"]
    assert (
        order.index("Perform first") < order.index("Pause between") < order.index("Perform second")
    )


def test_a_cliff_during_the_pause_is_handled_and_the_round_goes_on(tmp_path):
    rt = open_runtime(tmp_path, "train", config=PAUSED)
    try:
        run_until(rt, "the pause", lambda r: tip_name(r) == "Pause between")
        rt.robot.sim.roomba.set_cliff("front_left")
        rt.step()  # the driver reads the cliff at the end of this step, and stops the wheels
        assert rt.robot.sim.roomba.wheel_velocities == (0, 0)
        rt.step()  # the guard takes over from the pause
        assert statuses(rt)["Safety guard"] == "RUNNING"
        assert statuses(rt)["Pause between"] == "INVALID"
        rt.run(seconds=3)
        rt.robot.sim.roomba.set_cliff("front_left", False)
        run_until(rt, "the vote after the cliff", lambda r: r.counts.interactions >= 1)
    finally:
        rt.close()
