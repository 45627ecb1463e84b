"""``affecta tree``: draw a mode's behaviour tree (no robot needed: trees take config only).

It also checks the behaviour table the config names, so a researcher who edited it finds a
mistake here rather than when the robot starts."""

from __future__ import annotations

import argparse

from app.cli import UserError, add_config_option
from app.commands._common import config_from_args
from app.modes import MODES, TREE_FORMATS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tree", help="draw the behaviour tree of a mode")
    add_config_option(p)
    p.add_argument("--mode", choices=MODES, default="train", help="which tree (default: train)")
    p.add_argument("--format", choices=TREE_FORMATS, default="ascii", help="ascii, unicode or dot")
    p.set_defaults(handler=_tree)


def _tree(args: argparse.Namespace) -> int:
    from app.behavior_table import BehaviorTableError, configured_behavior_table
    from trees import TreeError, build_tree, render_tree

    config = config_from_args(args)
    try:  # (the table is what an edited config most often gets wrong; run would refuse it)
        configured_behavior_table(config)
    except BehaviorTableError as exc:
        raise UserError(str(exc)) from None
    try:
        root = build_tree(config, args.mode)
    except TreeError as exc:
        raise UserError(str(exc)) from None
    print(render_tree(root, args.format), end="")
    return 0
