"""``affecta config show``: print the effective configuration as TOML."""

from __future__ import annotations

import argparse
import json

from app.cli import add_config_option
from app.commands._common import config_from_args
from app.config import config_to_dict, to_toml


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("config", help="show the effective configuration")
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    show = actions.add_parser("show", help="print the effective config (defaults filled in)")
    add_config_option(show)
    show.add_argument("--json", action="store_true", help="print JSON instead of TOML")
    show.set_defaults(handler=_show)


def _show(args: argparse.Namespace) -> int:
    from app.map_attributes import new_map_factory
    from app.plugins import load_plugins

    config = config_from_args(args)
    # what a run checks beyond the file itself: every [attributes.NAME] has a plugin, and at
    # least one attribute is left enabled (so a config that shows is one a run accepts)
    plugins = load_plugins(config)
    plugins.check_sections(config)
    new_map_factory(config, plugins)
    data = config_to_dict(config)
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        print(f"# effective config (from {config.source})")
        print(
            "# [attributes.NAME] sections override an attribute plugin's own settings;"
            " `affecta plugins` lists every attribute with the settings it will run with"
        )
        print(to_toml(data), end="")
    return 0
