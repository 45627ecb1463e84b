"""Finding, loading and checking attribute plugins (pluggy).

Where plugins come from, in this order:

1. the built-ins, :data:`BUILTIN_PLUGINS` (modules in ``plugins/``);
2. every entry point in the group ``affecta`` (``[project.entry-points.affecta]`` in a
   plugin's ``pyproject.toml``), sorted by name, unless ``AFFECTA_DISABLE_PLUGIN_AUTOLOAD=1``;
3. plugin objects handed to :func:`load_plugins` by code (tests, notebooks).

All three are registered the same way: the module (or object) goes to
``PluginManager.register`` under its plugin name and its ``affecta_attributes`` hook is called.
Built-ins are not wired in by any other path, so they exercise exactly what an external plugin
does.

A broken plugin never stops the app: an import error, a hook that raises (anything but a
Ctrl-C or SIGTERM, :func:`app.stopping.is_interrupt`) or returns the wrong thing, a hook
refusing its settings while the config gives none (a required one missing), a sampler that
breaks the protocol, a plugin or attribute name that is already taken, each is logged with
the plugin's name, recorded in :attr:`PluginInfo.errors` (``affecta plugins`` shows it) and
that plugin (or sampler) is left out. Only a *configuration* naming an attribute no plugin
provides is an error, a :class:`~app.config.ConfigError` at ``attributes.NAME`` that lists the
attributes there are. While some plugin has errors, such a section may be the broken plugin's:
it is kept aside (:attr:`Plugins.unclaimed_sections`) and accepted only for an attribute a
stored map has, which a run then has missing
(:func:`app.map_attributes.with_unavailable_stand_ins`), so a broken plugin does not lock a
robot out of what it learned.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import importlib.metadata as metadata
import logging
import math
import os
import re
import traceback
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import pluggy

from app import __version__, hookspecs
from app.config import AttributeConfig, Config, ConfigError
from app.sampling import (
    DEFAULT_BUDGET_S,
    Attribute,
    SamplerError,
    SettingsError,
    check_sampler,
    check_weight,
    describe_exception,
    exception_text,
    expand_bounds,
    map_dimensions,
    map_weights,
    short_repr,
)
from app.stopping import is_interrupt

log = logging.getLogger(__name__)

#: Entry-point group external plugins register in.
ENTRY_POINT_GROUP = hookspecs.PROJECT_NAME
#: Set to ``1`` to load no external plugins (the built-ins still load).
DISABLE_AUTOLOAD_ENV = "AFFECTA_DISABLE_PLUGIN_AUTOLOAD"
#: Plugin names (comma- or space-separated) not to import at all, built-in or installed: one
#: that hangs or crashes at import is set aside without uninstalling it or every other plugin
#: (pytest's ``-p no:NAME``). A stored map goes on with its attributes missing.
DISABLE_PLUGINS_ENV = "AFFECTA_DISABLE_PLUGINS"
#: The built-in plugins: (plugin name, module).
BUILTIN_PLUGINS: tuple[tuple[str, str], ...] = (
    ("time_of_drive", "plugins.time_of_drive"),
    ("audio_level", "plugins.audio_level"),
    ("room_colour", "plugins.room_colour"),
)
#: ``PluginInfo.source`` of a built-in plugin (an external one names its distribution).
BUILTIN_SOURCE = "built-in"
#: ``PluginInfo.source`` of a plugin object handed to :func:`load_plugins` by code.
CODE_SOURCE = "code"


@dataclass(frozen=True)
class PluginInfo:
    """What is known about one plugin, loaded or not."""

    name: str
    version: str
    #: ``"built-in"``, the distribution it was installed with, or ``"code"``.
    source: str
    #: Where its code lives (module or ``module:object``).
    module: str
    #: The attributes it provides (accepted ones only), with their effective settings.
    attributes: tuple[Attribute, ...] = ()
    #: Why it, or some of its samplers, were refused; empty when all went well.
    errors: tuple[str, ...] = ()
    #: False when the plugin could not be imported or registered at all.
    loaded: bool = True
    #: True when :data:`DISABLE_PLUGINS_ENV` names it: not imported, and not a fault.
    disabled: bool = False
    #: True when it refused to start for settings the config does not give (not set up yet).
    unconfigured: bool = False

    @property
    def broken(self) -> bool:
        """Whether something is wrong with it (refused, or a sampler of it); a plugin the
        user disabled is not."""
        return (bool(self.errors) or not self.loaded) and not self.disabled

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "version": self.version,
            "source": self.source,
            "module": self.module,
            "loaded": self.loaded,
            "disabled": self.disabled,
            "errors": list(self.errors),
            "attributes": [attribute_json(a) for a in self.attributes],
        }


def attribute_json(a: Attribute) -> dict[str, Any]:
    """An attribute as plain data (``affecta plugins --json``)."""
    return {
        "name": a.name,
        "unit": a.unit,
        "bounds": a.display_bounds,
        "weight": a.weight,
        "enabled": a.enabled,
        "budget_s": a.budget_s,
        "dimensions": list(a.map_dimensions),
    }


@dataclass
class Plugins:
    """The loaded plugins and the attributes they provide; see :func:`load_plugins`."""

    manager: pluggy.PluginManager
    plugins: tuple[PluginInfo, ...]
    #: Every accepted attribute by name, enabled or not, in map order (sorted by name).
    attributes: dict[str, Attribute] = field(default_factory=dict)
    #: ``[attributes.NAME]`` sections no loaded plugin provides, kept aside rather than
    #: refused (while some plugin has errors, or when asked to): perhaps a broken or an
    #: uninstalled plugin's. Accepted only for an attribute a stored map has (it is then
    #: missing, see :mod:`app.map_attributes`); :meth:`check_sections` refuses the rest.
    unclaimed_sections: tuple[str, ...] = ()

    def check_sections(self, config: Config, accepted: Iterable[str] = ()) -> None:
        """ConfigError for an unclaimed section not in ``accepted`` (a stored map's
        attributes): with no map to go on with, a section for an attribute nothing measures
        is a mistake (a typo, most often), and a new map must not be made without what the
        config asks for."""
        kept = set(accepted)
        for name in self.unclaimed_sections:
            if name not in kept:
                raise ConfigError(config.source, f"attributes.{name}", self.missing(name))

    def missing(self, name: str) -> str:
        """Why no attribute ``name`` is there to use: what is available, and the plugins
        with errors or disabled, one of which may be the one that provides it."""
        available = ", ".join(sorted(self.attributes)) or "(none)"
        problem = f"no plugin provides an attribute {name!r}; available: {available}"
        broken = ", ".join(p.name for p in self.plugins if p.broken)
        if broken:
            problem += f" (plugins with errors: {broken}; `affecta plugins` says why)"
        off = ", ".join(p.name for p in self.plugins if p.disabled)
        if off:
            problem += f" (disabled by ${DISABLE_PLUGINS_ENV}: {off})"
        return problem

    @property
    def enabled(self) -> tuple[Attribute, ...]:
        """The attributes the robot measures, in map order."""
        return tuple(a for a in self.attributes.values() if a.enabled)

    @property
    def dimensions(self) -> tuple[str, ...]:
        """The context map's dimension names for the enabled attributes."""
        return map_dimensions(self.enabled)

    @property
    def weights(self) -> list[float]:
        """The context map's weight per dimension for the enabled attributes."""
        return map_weights(self.enabled)

    @property
    def failed(self) -> tuple[PluginInfo, ...]:
        """Plugins that could not be loaded at all (not those the user disabled)."""
        return tuple(p for p in self.plugins if not p.loaded and not p.disabled)


def disabled_plugins() -> frozenset[str]:
    """The plugin or distribution names :data:`DISABLE_PLUGINS_ENV` sets aside, each as
    :func:`_plain` makes it."""
    names = re.split(r"[\s,]+", os.environ.get(DISABLE_PLUGINS_ENV, "").strip())
    return frozenset(_plain(n) for n in names if n)


def _plain(name: str) -> str:
    """A name as it is matched against the disable list: case and ``-`` / ``_`` do not count
    (``affecta-light-level`` is the distribution of plugin ``light_level``; people type
    either, and both ways)."""
    return name.strip().lower().replace("-", "_")


def _is_disabled(disabled: frozenset[str], *names: str) -> bool:
    return any(_plain(n) in disabled for n in names)


def autoload_enabled() -> bool:
    """False when ``$AFFECTA_DISABLE_PLUGIN_AUTOLOAD`` is set to a true value."""
    value = os.environ.get(DISABLE_AUTOLOAD_ENV, "").strip().lower()
    return value not in ("1", "true", "yes", "on")


def make_manager() -> pluggy.PluginManager:
    """A plugin manager that knows affecta's hook specs and nothing else yet."""
    pm = pluggy.PluginManager(hookspecs.PROJECT_NAME)
    pm.add_hookspecs(hookspecs)
    return pm


@dataclass
class _Candidate:
    name: str
    version: str
    source: str
    module: str
    obj: Any = None
    error: str | None = None
    disabled: bool = False


def _builtin_candidates(
    builtins: Sequence[tuple[str, str]], disabled: frozenset[str] = frozenset()
) -> list[_Candidate]:
    out = []
    for name, module in builtins:
        c = _Candidate(name, __version__, BUILTIN_SOURCE, module)
        if _is_disabled(disabled, name):
            c.disabled = True
            out.append(c)
            continue
        try:
            c.obj = importlib.import_module(module)
        except BaseException as exc:  # (a sys.exit() on import must not end the app either)
            if is_interrupt(exc):  # (Ctrl-C, SIGTERM: a hung import must stay interruptible)
                raise
            log.debug("plugin %s: importing %s failed", name, module, exc_info=True)
            c.error = f"cannot import {module}: {_raised(exc, module)}"
        out.append(c)
    return out


def _entry_point_candidates(disabled: frozenset[str] = frozenset()) -> list[_Candidate]:
    """Every ``affecta`` entry point, imported unless ``disabled`` names it; a plugin name two
    distributions claim is refused for both, unimported (see :func:`_claimed_twice`)."""
    seen: set[tuple[str, str, str]] = set()
    found = []
    for ep in sorted(metadata.entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        key = (ep.name, ep.value, _distribution_name(ep))
        if key in seen:  # the same distribution found twice on sys.path
            continue
        seen.add(key)
        found.append(ep)
    claimed_twice = _claimed_twice(found)
    out = []
    for ep in found:
        dist = ep.dist
        c = _Candidate(
            ep.name,
            dist.version if dist is not None else "unknown",
            _distribution_name(ep),
            ep.value,
        )
        if _is_disabled(disabled, ep.name, c.source):
            c.disabled = True
        elif ep.name in claimed_twice:
            c.error = claimed_twice[ep.name]
        else:
            c.obj, c.error = _import_entry_point(ep)
        out.append(c)
    return out


def _distribution_name(ep: metadata.EntryPoint) -> str:
    return ep.dist.metadata["Name"] if ep.dist is not None else "unknown distribution"


def _claimed_twice(found: Sequence[metadata.EntryPoint]) -> dict[str, str]:
    """The problem of each plugin name that more than one installed distribution claims.

    Only one plugin may have a name, and which distribution pluggy would take is the order
    :mod:`importlib.metadata` finds them in, which nobody chose; the other would then take
    over unannounced whenever the first one fails to import, and a map that learned one
    plugin's readings would go on with another's. So neither is loaded, as for two plugins
    offering one attribute.
    """
    by_name: dict[str, list[str]] = {}
    for ep in found:
        by_name.setdefault(ep.name, []).append(f"{_distribution_name(ep)} ({ep.value})")
    return {
        name: (
            f"the plugin name {name!r} is claimed by {len(claims)} installed distributions: "
            f"{', '.join(claims)}; none of them is loaded: uninstall all but one, or rename "
            "an entry point"
        )
        for name, claims in by_name.items()
        if len(claims) > 1
    }


def _import_entry_point(ep: metadata.EntryPoint) -> tuple[Any, str | None]:
    """The entry point's object, or None and why it could not be imported."""
    log.debug("plugin %s: importing %s", ep.name, ep.value)
    try:
        with _loading(f"plugin {ep.name} ({_distribution_name(ep)}): importing {ep.value}"):
            return ep.load(), None
    except BaseException as exc:  # (a sys.exit() on import must not end the app either)
        if is_interrupt(exc):  # (Ctrl-C, SIGTERM: a hung import must stay interruptible)
            raise
        log.debug("plugin %s: importing %s failed", ep.name, ep.value, exc_info=True)
        return None, f"cannot import {ep.value}: {_raised(exc, ep.module)}"


def _raised(exc: BaseException, module: str | None = None) -> str:
    """``Type: message (at file:line)``: the line of the plugin's own code that raised, so its
    author need not rerun with ``-vv`` (which logs the whole traceback) to find it. The message
    is :func:`~app.sampling.describe_exception`'s: bounded, and said even when its ``__str__``
    raises.

    That is the innermost frame in the plugin's package (``module``'s top level), not in a
    library it called (``json.loads`` of a bad file raises in json's decoder); without one,
    the innermost frame.
    """
    frames = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in frames if module and _in_package(f.filename, module)]
    frame = ours[-1] if ours else frames[-1] if frames else None
    where = f" (at {frame.filename}:{frame.lineno})" if frame is not None else ""
    return f"{describe_exception(exc)}{where}"


def _in_package(filename: str, module: str) -> bool:
    """Whether ``filename`` is the top-level package (or module) of ``module``'s source."""
    top = module.split(".", 1)[0]
    parts = os.path.normpath(filename).split(os.sep)
    return top in parts[:-1] or os.path.splitext(parts[-1])[0] == top


def _code_candidates(extra: Iterable[tuple[str, Any]]) -> list[_Candidate]:
    out = []
    for name, obj in extra:
        module = getattr(obj, "__name__", None) or type(obj).__qualname__
        version = str(getattr(obj, "__version__", __version__))
        out.append(_Candidate(name, version, CODE_SOURCE, module, obj=obj))
    return out


def load_plugins(
    config: Config | None = None,
    *,
    autoload: bool | None = None,
    builtins: Sequence[tuple[str, str]] = BUILTIN_PLUGINS,
    extra: Iterable[tuple[str, Any]] = (),
    keep_unknown_sections: bool = False,
) -> Plugins:
    """Find, register and check every plugin; resolve each attribute's settings from config.

    ``autoload`` (default: :func:`autoload_enabled`) says whether entry points are loaded;
    ``builtins`` are (plugin name, module) pairs; ``extra`` are (name, plugin object) pairs
    registered after them. Raises :class:`ConfigError` for an ``[attributes.NAME]`` section
    naming an attribute no loaded plugin provides, unless some plugin has errors or
    ``keep_unknown_sections`` (a caller with a stored map at hand: then such sections are
    :attr:`Plugins.unclaimed_sections`, for :meth:`Plugins.check_sections`), and for a
    section whose own values are wrong (bounds, settings the config gives that their plugin
    refuses).
    """
    config = config if config is not None else Config()
    if autoload is None:
        autoload = autoload_enabled()
    disabled = disabled_plugins()
    with _loading("the built-in plugins"):
        candidates = _builtin_candidates(builtins, disabled)
    if autoload:
        # (each import names itself if interrupted)
        candidates += _entry_point_candidates(disabled)
    candidates += _code_candidates(extra)
    unknown = disabled - {  # (what _is_disabled matches: a built-in's name, an installed
        _plain(n)  # one's name or distribution; code plugins are never disabled)
        for c in candidates
        if c.source != CODE_SOURCE
        for n in ((c.name,) if c.source == BUILTIN_SOURCE else (c.name, c.source))
    }
    if unknown:  # (a typo would set nothing aside, and the hang it was for come back)
        log.warning(
            "$%s names %s, which no plugin or distribution is called; the plugins are: %s",
            DISABLE_PLUGINS_ENV,
            ", ".join(sorted(unknown)),
            ", ".join(c.name for c in candidates) or "(none)",
        )

    pm = make_manager()
    infos: list[PluginInfo] = []
    attributes: dict[str, Attribute] = {}
    clashes: dict[str, str] = {}
    for c in candidates:
        with _loading(f"plugin {c.name} ({c.source}): its affecta_attributes hook"):
            infos.append(_register(pm, c, config, attributes, clashes))
    _drop_clashes(attributes, infos, clashes)
    unclaimed = _check_config(config, attributes, infos, keep=keep_unknown_sections)
    ordered = {name: attributes[name] for name in sorted(attributes)}
    return Plugins(
        manager=pm, plugins=tuple(infos), attributes=ordered, unclaimed_sections=unclaimed
    )


@contextlib.contextmanager
def _loading(what: str) -> Iterator[None]:
    """Say what was being loaded when a Ctrl-C ends a load that hangs (a plugin's import or
    hook waiting on a device, a lock, the network): otherwise nothing tells which plugin."""
    try:
        yield
    except BaseException as exc:
        if is_interrupt(exc):  # (Ctrl-C, or SIGTERM while a command starts)
            log.error("interrupted while loading %s; is it stuck? (-vv logs each step)", what)
        raise


def _refuse(c: _Candidate, problem: str) -> PluginInfo:
    log.error("plugin %s (%s): refused: %s", c.name, c.source, problem)
    return PluginInfo(c.name, c.version, c.source, c.module, errors=(problem,), loaded=False)


def _register(
    pm: pluggy.PluginManager,
    c: _Candidate,
    config: Config,
    taken: dict[str, Attribute],
    clashes: dict[str, str],
) -> PluginInfo:
    if c.disabled:
        log.info("plugin %s (%s): disabled by $%s; not imported", c.name, c.source,
                 DISABLE_PLUGINS_ENV)  # fmt: skip
        return PluginInfo(c.name, c.version, c.source, c.module, loaded=False, disabled=True)
    if c.error is not None:
        return _refuse(c, c.error)
    if pm.has_plugin(c.name):
        other = pm.get_plugin(c.name)
        return _refuse(
            c, f"the plugin name {c.name!r} is already taken by {_describe(other)}; rename it"
        )
    if pm.is_registered(c.obj):  # one module under two entry-point names
        return _refuse(
            c,
            f"{_describe(c.obj)} is already registered as plugin "
            f"{pm.get_name(c.obj)!r}; give it one entry point",
        )
    try:
        pm.register(c.obj, name=c.name)
    except BaseException as exc:  # pluggy's validation (unknown arguments, ...), or the
        if is_interrupt(exc):  # plugin's own attribute raising as pluggy reads it
            raise
        return _refuse(c, f"cannot register: {describe_exception(exc)}")

    errors: list[str] = _hook_problems(pm, c)
    unconfigured = False
    accepted: list[Attribute] = []
    for impl in pm.hook.affecta_attributes.get_hookimpls():
        if impl.plugin_name != c.name:
            continue
        if impl.wrapper or impl.hookwrapper:
            # each plugin's hook is called on its own (so a fault is that plugin's, and the
            # others still load), not through pluggy's chain: there is nothing to wrap
            errors.append(
                "affecta_attributes is a wrapper (@hookimpl(wrapper=True) or hookwrapper): "
                "affecta calls each plugin's hook on its own, so there is nothing to wrap; "
                "make it a plain @hookimpl returning your samplers"
            )
            continue
        kwargs = {"config": config}
        log.debug("plugin %s: calling its affecta_attributes()", c.name)
        try:
            result = impl.function(**{a: kwargs[a] for a in impl.argnames if a in kwargs})
        except SettingsError as exc:  # the user's settings, refused by the plugin: the config's
            errors.append(_settings_refused(c, exc, config))
            unconfigured = True
            continue
        except BaseException as exc:  # (a hook's sys.exit(), a CancelledError: its error too)
            if is_interrupt(exc):
                raise
            log.debug("plugin %s: affecta_attributes() raised", c.name, exc_info=True)
            home = getattr(impl.function, "__module__", None) or c.module
            errors.append(f"affecta_attributes() raised {_raised(exc, home)}")
            continue
        if result is None:  # (a forgotten return: it would silently offer nothing)
            errors.append(
                "affecta_attributes() returned None: return a list of samplers "
                "(an empty list to offer none)"
            )
            continue
        if isinstance(result, str | bytes) or not isinstance(result, Sequence | set | frozenset):
            errors.append(
                f"affecta_attributes() must return a list of samplers, got {short_repr(result)}"
            )
            continue
        try:
            samplers = list(result)  # (a sequence of its own making runs its code)
        except BaseException as exc:
            if is_interrupt(exc):
                raise
            errors.append(f"reading what affecta_attributes() returned raised {_raised(exc)}")
            continue
        for sampler in samplers:
            try:
                attribute = _resolve(sampler, c.name, config, builtin=c.source == BUILTIN_SOURCE)
            except ConfigError:
                raise  # the user's [attributes.NAME] is wrong, not the plugin: refuse the config
            except SamplerError as exc:
                errors.append(f"sampler refused: {exc}")
                continue
            except BaseException as exc:  # a property that raises, a declaration of a wrong type
                if is_interrupt(exc):
                    raise
                errors.append(
                    f"sampler refused: reading its declarations raised {describe_exception(exc)}"
                )
                continue
            if attribute.name in taken and taken[attribute.name].plugin == c.name:
                errors.append(
                    f"sampler refused: affecta_attributes() returned two samplers named "
                    f"{attribute.name!r}; the first is measured"
                )
                continue
            if attribute.name in taken:
                owner = taken[attribute.name].plugin
                errors.append(
                    f"sampler refused: the attribute name {attribute.name!r} is already "
                    f"registered by plugin {owner!r}; rename it"
                )
                clashes.setdefault(attribute.name, owner)  # neither may fill that dimension
                continue
            taken[attribute.name] = attribute
            accepted.append(attribute)
    for e in errors:
        log.error("plugin %s (%s): %s", c.name, c.source, e)
    return PluginInfo(
        c.name,
        c.version,
        c.source,
        c.module,
        attributes=tuple(sorted(accepted, key=lambda a: a.name)),
        errors=tuple(errors),
        unconfigured=unconfigured,
    )


def _settings_refused(c: _Candidate, exc: SettingsError, config: Config) -> str:
    """What the plugin's refusal of its settings is: a ConfigError at
    ``attributes.NAME.settings`` when the config gives settings there (a typo, a bad value:
    the user's to fix, said where it is, never a missing attribute), else the plugin's error.

    Without any settings of its own in the config, a plugin that needs some (a required
    setting: a port, a calibration file) is not yet set up rather than the config wrong: a
    config error there would make ``affecta plugins`` list nothing and have ``affecta
    doctor`` ask to fix a section nobody wrote. So it is listed like a broken plugin (its
    attributes left out), and its error says which table to add.
    """
    name = exc.attribute
    where = f"attributes.{name}.settings"
    message = exception_text(exc)
    section = config.attributes.get(name) if isinstance(name, str) else None
    if section is not None and section.settings:
        raise ConfigError(config.source, where, f"plugin {c.name}: {message}") from None
    return (
        f"{where}: {message}; the config ({config.source}) has no settings for it: add an "
        f"[{where}] table with what the plugin needs"
    )


def _hook_problems(pm: pluggy.PluginManager, c: _Candidate) -> list[str]:
    """What would make a just registered plugin silently provide nothing: a hook name affecta
    does not have (a typo: what pluggy's ``check_pending`` finds, here per plugin), a hook
    function left unmarked, or no hook at all (an entry point aimed at the wrong module)."""
    known = sorted(name for name, caller in vars(pm.hook).items() if caller.spec is not None)
    problems = []
    implemented = []
    for name, caller in vars(pm.hook).items():
        if not any(impl.plugin_name == c.name for impl in caller.get_hookimpls()):
            continue
        if caller.spec is None:
            problems.append(
                f"{name} is not an affecta hook (the hooks are: {', '.join(known)}); "
                "is it misspelt?"
            )
        else:
            implemented.append(name)
    for name in known:
        if name not in implemented and callable(getattr(c.obj, name, None)):
            problems.append(f"{name} is not marked @hookimpl (from app import hookimpl)")
            implemented.append(name)  # (said once: not also "implements no hook")
    if not implemented and not problems:
        problems.append(
            f"implements no affecta hook ({', '.join(known)}): is the entry point "
            f"{c.module!r} the module that defines it?"
        )
    return problems


def _drop_clashes(
    attributes: dict[str, Attribute], infos: list[PluginInfo], clashes: dict[str, str]
) -> None:
    """Take an attribute name two external plugins claim away from the first one too.

    Which of them registers first is only the sort order of their entry points, and a map
    that learned one plugin's readings must never go on with another's under the same name.
    So neither is measured (a stored map then has it missing) and both say why. A built-in's
    name stays the built-in's: a newcomer cannot take it over or knock it out.
    """
    sources = {info.name: info.source for info in infos}
    for name, owner in clashes.items():
        if sources.get(owner) == BUILTIN_SOURCE:
            continue
        attributes.pop(name, None)
        problem = (
            f"sampler {name!r} refused: another plugin also provides an attribute named "
            f"{name!r}, so neither is measured; uninstall one or rename it"
        )
        log.error("plugin %s: %s", owner, problem)
        for i, info in enumerate(infos):
            if info.name == owner:
                kept = tuple(a for a in info.attributes if a.name != name)
                infos[i] = dataclasses.replace(
                    info, attributes=kept, errors=(*info.errors, problem)
                )


def _describe(plugin: Any) -> str:
    return getattr(plugin, "__name__", None) or type(plugin).__qualname__


def _resolve(sampler: Any, plugin: str, config: Config, *, builtin: bool = False) -> Attribute:
    """The sampler's declarations, checked, with the config's ``[attributes.NAME]`` applied."""
    name, unit, dims, bounds = check_sampler(sampler)
    section = config.attributes.get(name, AttributeConfig())
    if builtin and section.settings:  # (the built-ins take none: a typo must not pass silently)
        raise ConfigError(
            config.source,
            f"attributes.{name}.settings",
            f"the built-in {name} has no settings of its own, got {sorted(section.settings)}",
        )
    enabled = getattr(sampler, "enabled", True)
    if not isinstance(enabled, bool):
        raise SamplerError(f"sampler {name!r}: enabled must be true or false, got {enabled!r}")
    budget = getattr(sampler, "budget_s", DEFAULT_BUDGET_S)
    if (
        isinstance(budget, bool)
        or not isinstance(budget, int | float)
        or not budget > 0
        or not math.isfinite(budget)
    ):
        raise SamplerError(
            f"sampler {name!r}: budget_s must be a finite number > 0 (the longest one sample "
            f"may take), got {budget!r}"
        )
    weight = check_weight(getattr(sampler, "weight", None), f"sampler {name!r}")
    if section.bounds is not None:
        try:
            bounds = expand_bounds(section.bounds, len(bounds), name)
        except SamplerError as exc:
            raise ConfigError(config.source, f"attributes.{name}.bounds", str(exc)) from None
    return Attribute(
        sampler=sampler,
        plugin=plugin,
        name=name,
        unit=unit,
        dimensions=dims,
        bounds=bounds,
        weight=weight if section.weight is None else section.weight,
        enabled=enabled if section.enabled is None else section.enabled,
        budget_s=float(budget if section.budget_s is None else section.budget_s),
    )


def _suspects(infos: Iterable[PluginInfo]) -> str:
    """The plugins with errors and those disabled, as a refusal names them (one of them may
    provide the attribute asked for); empty when there are none."""
    infos = list(infos)
    broken = [p.name for p in infos if p.broken]
    off = [p.name for p in infos if p.disabled]
    return "; ".join(
        [
            *([f"plugins with errors: {', '.join(broken)}"] if broken else []),
            *([f"disabled by ${DISABLE_PLUGINS_ENV}: {', '.join(off)}"] if off else []),
        ]
    )


def _check_config(
    config: Config, attributes: dict[str, Attribute], infos: list[PluginInfo], *, keep: bool
) -> tuple[str, ...]:
    """ConfigError for a section naming an attribute no plugin provides; such sections are
    returned instead while some plugin has errors (they may be its) or with ``keep`` (the
    caller checks them against a stored map: :meth:`Plugins.check_sections`)."""
    whose = _suspects(infos)  # (one of these may be the section's)
    unclaimed = []
    for name in config.attributes:
        if name in attributes:
            continue
        if keep or whose:
            if whose:
                log.warning(
                    "%s: attributes.%s: no plugin provides it; %s, so it may be one of theirs",
                    config.source,
                    name,
                    whose,
                )
            unclaimed.append(name)
            continue
        available = ", ".join(sorted(attributes)) or "(none)"
        problem = f"no plugin provides an attribute {name!r}; available: {available}"
        raise ConfigError(config.source, f"attributes.{name}", problem)
    return tuple(unclaimed)


__all__ = [
    "BUILTIN_PLUGINS",
    "BUILTIN_SOURCE",
    "CODE_SOURCE",
    "DISABLE_AUTOLOAD_ENV",
    "DISABLE_PLUGINS_ENV",
    "ENTRY_POINT_GROUP",
    "PluginInfo",
    "Plugins",
    "attribute_json",
    "autoload_enabled",
    "disabled_plugins",
    "load_plugins",
    "make_manager",
]
