"""``affecta map extend``: add a newly configured attribute to a learned map.

When a plugin is installed (or an attribute enabled) after the robot has learned, the stored
map lacks that dimension and the robot refuses to mix the two. This command copies the map,
with the new dimension added and every vote kept, into a new state directory; the old one is
only read (see :mod:`app.map_attributes` for why it is a copy).
"""

from __future__ import annotations

import argparse

from app.cli import UserError, add_config_option, directory_value, seed_value
from app.commands._common import config_from_args, plugins_for_state
from app.store import StoreError, resolve_state_dir


def register_extend(actions: argparse._SubParsersAction) -> None:
    """Add ``extend`` to the ``affecta map`` actions."""
    extend = actions.add_parser(
        "extend",
        help="copy the map into a new state dir with a new attribute added (votes kept)",
    )
    extend.add_argument(
        "--state",
        type=directory_value,
        metavar="DIR",
        help="the state directory holding the map (read only)",
    )
    extend.add_argument(
        "--attribute",
        metavar="NAME",
        required=True,
        action="append",
        help="an attribute to add (see affecta plugins); repeat it to add several at once",
    )
    extend.add_argument(
        "--to",
        type=directory_value,
        metavar="NEWDIR",
        required=True,
        help="a new state directory for the extended map",
    )
    extend.add_argument(
        "--fill",
        type=float,
        metavar="X",
        help="value in [0, 1] every node gets in the new dimension (default: uniform random)",
    )
    extend.add_argument("--seed", type=seed_value, help="seed of the random fill")
    add_config_option(extend)
    extend.set_defaults(handler=_extend)


def _extend(args: argparse.Namespace) -> int:
    from app.map_attributes import extend_store, with_unavailable_stand_ins

    config = config_from_args(args)
    # (a section for an attribute nobody provides is judged against the map, as a run does)
    plugins, layout = plugins_for_state(config, args.state)
    names = list(dict.fromkeys(args.attribute))  # (a name given twice is added once)
    attributes = []
    for name in names:
        attribute = plugins.attributes.get(name)
        if attribute is None:  # (naming a broken or disabled plugin that may be its)
            raise UserError(plugins.missing(name))
        if not attribute.enabled:
            raise UserError(
                f"{name} is disabled in the config; enable it "
                f"([attributes.{name}] enabled = true) before adding it to the map"
            )
        attributes.append(attribute)
    if args.fill is not None and not 0 <= args.fill <= 1:
        raise UserError(f"--fill must be in [0, 1], got {args.fill}")
    try:
        source = resolve_state_dir(args.state, config.store.state_dir, create=False)
        # the order a run will expect: the map's attributes it does not measure now stay
        # where they are (as the run's stand-ins do), or no run could use the new map
        expected = with_unavailable_stand_ins(plugins, layout).dimensions
        extended = extend_store(
            source,
            args.to,
            attributes,
            expected,
            config=config,
            fill=args.fill,
            seed=args.seed,
        )
    except (StoreError, ValueError) as exc:
        raise UserError(str(exc)) from None
    print(
        f"extended the map of {source} with {', '.join(names)} "
        f"(now {', '.join(extended.attributes)}) into {args.to}; run with --state {args.to}"
    )
    return 0
