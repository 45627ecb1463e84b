"""``affecta config show``: print the effective configuration as TOML."""

from __future__ import annotations

import argparse
import json

from app.cli import add_config_option, directory_value
from app.commands._common import config_from_args, plugins_for_state
from app.config import config_to_dict, to_toml


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("config", help="show the effective configuration")
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    show = actions.add_parser("show", help="print the effective config (defaults filled in)")
    add_config_option(show)
    show.add_argument("--json", action="store_true", help="print JSON instead of TOML")
    show.add_argument(
        "--state",
        type=directory_value,
        metavar="DIR",
        help="judge the attribute sections as a run on this state directory would (default: "
        "$AFFECTA_STATE_DIR, else the config's, else the user state dir): a section for an "
        "attribute its stored map has is fine even with that plugin gone",
    )
    show.set_defaults(handler=_show)


def _show(args: argparse.Namespace) -> int:
    from app.map_attributes import (
        new_map_factory,
        require_something_measured,
        with_unavailable_stand_ins,
    )

    config = config_from_args(args)
    # what a run on the state directory checks beyond the file itself: every
    # [attributes.NAME] has a plugin (or is an attribute the stored map has), and something
    # with a weight is measured (so a config that shows is one a run there accepts)
    plugins, layout = plugins_for_state(config, args.state)
    fitted = with_unavailable_stand_ins(plugins, layout)
    new_map_factory(config, fitted)
    if layout is not None:
        require_something_measured(fitted, config)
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
