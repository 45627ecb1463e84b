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
    show.add_argument(
        "--state",
        metavar="DIR",
        help="judge the attribute sections as a run on this state directory would: a section "
        "for an attribute its stored map has is fine even with that plugin gone",
    )
    show.set_defaults(handler=_show)


def _show(args: argparse.Namespace) -> int:
    from app.map_attributes import new_map_factory, with_unavailable_stand_ins
    from app.plugins import load_plugins

    config = config_from_args(args)
    # what a run checks beyond the file itself: every [attributes.NAME] has a plugin (or is
    # an attribute the stored map has), and at least one attribute is left enabled (so a
    # config that shows is one a run accepts)
    layout = _stored_layout(args.state) if args.state is not None else None
    plugins = load_plugins(config, keep_unknown_sections=True)
    plugins.check_sections(
        config, accepted=() if layout is None else {d.split(".", 1)[0] for d in layout[0]}
    )
    new_map_factory(config, with_unavailable_stand_ins(plugins, layout))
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


def _stored_layout(state: str) -> tuple[tuple[str, ...], tuple[float, ...]] | None:
    from app.cli import UserError
    from app.store import Store, StoreError, store_path

    path = store_path(state)
    if not path.is_file():
        raise UserError(f"no store in {state}")
    try:
        with Store.open(path, create=False, readonly=True) as store:
            return store.map_layout()
    except StoreError as exc:
        raise UserError(str(exc)) from None
