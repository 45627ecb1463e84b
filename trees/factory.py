"""The three trees of the paper's experiment, built from the config alone (no robot needed).

Every tree has the same reactive root: a Selector *without* memory whose first child is the
safety guard and whose second child is the task, a Sequence *with* memory. Each tick the guard
is ticked first; while it is clear it fails and the task runs; while it recovers from a bump it
is RUNNING and the task is stopped (its running behaviour's ``terminate()`` stops the wheels
and antenna). The root repeats: when the task ends (success, or a wait for a person that timed
out), the next tick starts the next round.

``explore`` (training phase one)
    measure -> identify (update the map) -> finish round.
``train`` (phase two, the interaction loop)
    measure -> identify (update) -> wait for person -> pick candidates -> ask for vote
    (say the intro, perform the first, perform the second, ask and wait for the answer) ->
    learn -> say thanks -> finish round.
``validate``
    measure (the paper's 3 attempts, averaged) -> identify (locate only) -> wait for person ->
    perform the node's best -> finish round. Nothing is learned.

Set up a tree with ``root.setup_with_descendants()``-style ``py_trees.trees.BehaviourTree(root)
.setup(services=Services(...))``; see :mod:`app.runtime`.
"""

from __future__ import annotations

import py_trees

from app import modes
from app.config import Config
from behaviors.candidates import PickCandidates
from behaviors.common import FinishRound
from behaviors.identify import IdentifyContext
from behaviors.learn import Learn
from behaviors.measure import MeasureContext
from behaviors.perform import PerformBehaviour
from behaviors.person import WaitForPerson
from behaviors.safety import SafetyGuard
from behaviors.speech import Speak
from behaviors.vote import AskForVote

MODES = modes.MODES
FORMATS = modes.TREE_FORMATS


def create_tree(config: Config, mode: str) -> py_trees.behaviour.Behaviour:
    """The root of the ``mode`` tree ("explore", "train" or "validate"), not yet set up."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; the modes are {', '.join(MODES)}")
    t = config.tree
    wait = WaitForPerson(
        timeout_s=t.person_timeout_s,
        look_interval_s=t.look_interval_s,
        max_distance_m=t.person_max_distance_m,
    )
    children: list[py_trees.behaviour.Behaviour]
    if mode == "explore":
        children = [MeasureContext(t.samples), IdentifyContext(learn=True)]
    elif mode == "train":
        ask = py_trees.composites.Sequence(
            name="Ask for vote",
            memory=True,
            children=[
                Speak(t.intro, name="Say intro"),
                PerformBehaviour("first", limit_s=t.perform_limit_s, max_breaks=t.perform_breaks),
                PerformBehaviour("second", limit_s=t.perform_limit_s, max_breaks=t.perform_breaks),
                AskForVote(t.question, timeout_s=t.vote_timeout_s),
            ],
        )
        children = [
            MeasureContext(t.samples),
            IdentifyContext(learn=True),
            wait,
            PickCandidates(),
            ask,
            Learn(),
            Speak(t.thanks, name="Say thanks"),
        ]
    else:
        children = [
            MeasureContext(t.validate_samples),
            IdentifyContext(learn=False),
            wait,
            PerformBehaviour("best", limit_s=t.perform_limit_s, max_breaks=t.perform_breaks),
        ]
    task = py_trees.composites.Sequence(
        name=f"{mode.capitalize()} round", memory=True, children=[*children, FinishRound()]
    )
    root = py_trees.composites.Selector(
        name=f"Affecta ({mode})", memory=False, children=[SafetyGuard(), task]
    )
    check_unique_names(root)
    return root


def check_unique_names(root: py_trees.behaviour.Behaviour) -> None:
    """Refuse a tree in which two behaviours share a name.

    A round remembers the steps it has done by name (so a safety stop resumes where it was),
    and the transition log records each change by name: a second ``Speak`` left with its
    default name would be taken as done and silently skipped, and the log could not tell the
    two apart. ValueError naming the duplicates.
    """
    seen: dict[str, int] = {}
    for node in root.iterate():
        seen[node.name] = seen.get(node.name, 0) + 1
    twice = sorted(name for name, count in seen.items() if count > 1)
    if twice:
        names = ", ".join(f"{name!r} ({seen[name]}x)" for name in twice)
        raise ValueError(
            f"the tree has behaviours sharing a name: {names}; give each its own name "
            "(e.g. Speak(text, name='Say goodbye')): a round remembers its steps, and the "
            "transition log its changes, by name"
        )


def render_tree(root: py_trees.behaviour.Behaviour, fmt: str = "ascii") -> str:
    """The tree drawn as text: "ascii", "unicode" or Graphviz "dot"."""
    if fmt == "ascii":
        return py_trees.display.ascii_tree(root)
    if fmt == "unicode":
        return py_trees.display.unicode_tree(root)
    if fmt == "dot":
        return str(py_trees.display.dot_tree(root).to_string())
    raise ValueError(f"unknown format {fmt!r}; the formats are {', '.join(FORMATS)}")
