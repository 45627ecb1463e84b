"""The modes a tree is made for, and the ways a tree can be drawn: names only.

``explore`` is the paper's training phase one (measure and build the map), ``train`` phase two
(the full interaction loop) and ``validate`` the validation (perform the node's best, learn
nothing). They live here, apart from :mod:`trees.factory`, so that the command line can offer
them without importing py_trees and every behaviour (which costs a fifth of a second, more on
a Raspberry Pi, on every ``affecta`` command).
"""

from __future__ import annotations

#: The tree modes, in the order the paper runs them.
MODES: tuple[str, ...] = ("explore", "train", "validate")
#: How ``affecta tree`` can draw a tree (py_trees' ascii, unicode and dot renderings).
TREE_FORMATS: tuple[str, ...] = ("ascii", "unicode", "dot")

__all__ = ["MODES", "TREE_FORMATS"]
