"""Assembling the behaviours into the robot's trees: :func:`create_tree` (config, mode)."""

from trees.factory import MODES, check_unique_names, create_tree, render_tree

__all__ = ["MODES", "check_unique_names", "create_tree", "render_tree"]
