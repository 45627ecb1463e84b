"""A pause between the two behaviours the robot shows, so people can tell them apart.

``[tree] factory = "affecta_pause:create_tree"`` makes every command (``affecta tree``,
``simulate``, ``run``, ``experiment``) use this module's trees: the paper's, with a
:class:`Pause` between Perform first and Perform second in ``train``. Both are what a tree
change usually needs: a behaviour of its own, written to the app's lifecycle, and a function
that puts it into the paper's tree.
"""

from __future__ import annotations

import py_trees
from py_trees.common import Status

from app.config import Config
from behaviors.common import Step
from trees import create_tree as paper_tree
from trees import find_node

#: Seconds the robot stands still between the two behaviours.
PAUSE_S = 2.0


class Pause(Step):
    """Stand still, with a neutral face, for ``seconds``; then SUCCESS.

    A :class:`behaviors.common.Step`: ``on_start`` runs once when the step begins,
    ``on_tick`` does one bounded piece of work per tick and never waits (the time comes from
    the robot's clock, virtual in simulation), and ``on_stop`` cleans up however the step
    ended, a safety stop included. A step that succeeded is done for the round: after a bump
    the round resumes after it, not with it.
    """

    def __init__(self, seconds: float = PAUSE_S, name: str = "Pause") -> None:
        if not seconds > 0:
            raise ValueError(f"a pause lasts > 0 s, got {seconds}")
        super().__init__(name=name)
        self.seconds = seconds
        self._until = 0.0

    def on_start(self) -> None:
        s = self.s
        s.robot.base.stop()
        s.robot.face.show("neutral", 0)
        self._until = s.clock.now() + self.seconds

    def on_tick(self) -> Status:
        return Status.SUCCESS if self.s.clock.now() >= self._until else Status.RUNNING


def create_tree(config: Config, mode: str) -> py_trees.behaviour.Behaviour:
    """The paper's ``mode`` tree; in ``train``, with a pause between the two behaviours."""
    root = paper_tree(config, mode)
    if mode == "train":
        show = find_node(root, "Ask for vote")
        after = show.children.index(find_node(root, "Perform first"))
        show.insert_child(Pause(PAUSE_S, name="Pause between"), after + 1)
    return root
