"""``affecta plugins``: list every plugin, where it came from and the attributes it provides.

The first thing to run after installing a plugin: it shows whether the plugin was found
(built-in, or the distribution it came with), whether it loaded, and with which unit, bounds,
weight and enabled state each attribute will be used under the current config. It exits 1
when any plugin or sampler was refused (the listing says why), so a plugin's CI can check it.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING

from app.cli import add_config_option, directory_value
from app.commands._common import config_from_args, plugins_for_state

if TYPE_CHECKING:
    from app.plugins import PluginInfo


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("plugins", help="list the attribute plugins and what they measure")
    add_config_option(parser)
    parser.add_argument(
        "--state",
        type=directory_value,
        metavar="DIR",
        help="judge [attributes.NAME] sections against this state directory's stored map, as "
        "a run there would (default: $AFFECTA_STATE_DIR, else the config's, else the user's)",
    )
    parser.add_argument(
        "--json",
        action="store_true",
        help="print a JSON array of plugins (name, version, source, attributes, errors)",
    )
    parser.set_defaults(handler=_plugins)


def _plugins(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    plugins, _ = plugins_for_state(config, args.state)  # (a leftover section a run accepts)
    for name in plugins.unclaimed_sections:
        print(
            f"# [attributes.{name}]: no loaded plugin provides it; the stored map has it, so a "
            "run goes on with it missing",
            file=sys.stderr,
        )
    if args.json:
        print(json.dumps([p.to_json() for p in plugins.plugins], indent=2))
    else:
        print(render_plugins(plugins.plugins), end="")
    # 1 when a plugin, or one of its samplers, was refused: a plugin's CI can tell
    return 1 if any(p.broken for p in plugins.plugins) else 0


def render_plugins(infos: tuple[PluginInfo, ...]) -> str:
    """The text listing: one block per plugin, one line per attribute."""
    from app.plugins import DISABLE_PLUGINS_ENV

    lines: list[str] = []
    for p in infos:
        status = "" if p.loaded else "  NOT LOADED"
        if p.disabled:
            status = f"  disabled by ${DISABLE_PLUGINS_ENV}"
        lines.append(f"{p.name} {p.version} ({p.source}: {p.module}){status}")
        for a in p.attributes:
            shown = ", ".join(f"[{low:g}, {high:g}]" for low, high in dict.fromkeys(a.bounds))
            dims = f"  dimensions {', '.join(a.map_dimensions)}" if a.dimensions else ""
            lines.append(
                f"  {a.name}: unit {a.unit or '-'}, bounds {shown}, weight {a.weight:g}, "
                f"{'enabled' if a.enabled else 'disabled'}, budget {a.budget_s:g}s{dims}"
            )
        if not p.attributes and p.loaded and not p.errors:
            lines.append("  (no attributes)")
        for e in p.errors:
            lines.append(f"  error: {e}")
    if not infos:
        lines.append("no plugins found")
    return "\n".join(lines) + "\n"
