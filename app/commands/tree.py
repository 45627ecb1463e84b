"""``affecta tree``: draw a mode's behaviour tree (no robot needed: trees take config only)."""

from __future__ import annotations

import argparse

from app.cli import add_config_option
from app.commands._common import config_from_args
from app.modes import MODES, TREE_FORMATS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tree", help="draw the behaviour tree of a mode")
    add_config_option(p)
    p.add_argument("--mode", choices=MODES, default="train", help="which tree (default: train)")
    p.add_argument("--format", choices=TREE_FORMATS, default="ascii", help="ascii, unicode or dot")
    p.set_defaults(handler=_tree)


def _tree(args: argparse.Namespace) -> int:
    from trees import create_tree, render_tree

    config = config_from_args(args)
    print(render_tree(create_tree(config, args.mode), args.format), end="")
    return 0
