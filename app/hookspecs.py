"""The public plugin API: the hooks an affecta plugin implements, kept stable.

Every attribute the robot measures (the built-ins included) comes from a plugin: a module with
functions marked ``@hookimpl`` whose names are the hook names below. pluggy calls hooks with
keyword arguments only, so a plugin may accept fewer arguments than the spec lists, and new
arguments can be added to a spec later without breaking existing plugins.

A minimal plugin::

    from app import hookimpl

    class LightLevel:
        name = "light_level"
        unit = "lux"
        bounds = (0.0, 1000.0)
        weight = 1.0
        def start(self, robot, clock): ...
        def poll(self): ...      # float | tuple[float, ...] | None (None = still measuring)
        def cancel(self): ...

    @hookimpl
    def affecta_attributes(config):
        return [LightLevel()]

The sampler protocol (what ``affecta_attributes`` returns) is :class:`app.sampling.Sampler`;
``docs/writing-plugins.md`` walks through writing, installing and testing a plugin.

There is one hook. Vote sources and behaviours are not plugin points (yet): the robot has one
fixed set of four behaviours the map's statistics are indexed by, and votes come from the
runtime's own inputs, so a hook for either would have no caller to keep it honest.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import pluggy

if TYPE_CHECKING:
    from app.config import Config
    from app.sampling import Sampler

#: pluggy project name; also the entry-point group external plugins are found in.
PROJECT_NAME = "affecta"

#: Marks a hook specification (only this module uses it).
hookspec = pluggy.HookspecMarker(PROJECT_NAME)
#: Marks a plugin's hook implementation: ``from app import hookimpl``.
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)


@hookspec
def affecta_attributes(config: Config) -> Sequence[Sampler]:  # type: ignore[empty-body]
    """Return the attribute samplers this plugin offers (a list, may be empty).

    ``config`` is the effective :class:`app.config.Config`. A plugin's own settings are
    ``config.attributes[NAME].settings`` (the TOML table ``[attributes.NAME.settings]``),
    passed on unchecked: check them, and raise :class:`app.sampling.SettingsError` to refuse
    one, a bad value as much as an unknown key, which the app then says as a config error. A
    required setting missing while the config has no settings for the plugin at all is no typo
    to point at: the plugin is then listed with that error, as a broken one. Any other
    exception (anything but a ``KeyboardInterrupt``) counts the plugin as broken. Enabling,
    weights and bounds from the config are applied by the app, so a plugin need not look at
    them. Called once when plugins are loaded; each returned sampler is reused for every
    sample, so keep per-sample state in ``start``. Return ``[]`` to offer nothing (``None`` is
    taken for a forgotten return and reported). An attribute ``name`` two plugins both offer is
    measured by neither, unless one of them is a built-in, which keeps its name.
    """
