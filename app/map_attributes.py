"""Which attribute each map dimension is: building, checking and extending the map's layout.

A context map records the name of each of its dimensions (:attr:`ContextMap.attributes`), and
the configured plugins say which dimensions the robot measures now
(:attr:`app.plugins.Plugins.dimensions`). When the two differ, the numbers must never be
mixed: a stored map built from ``time_of_drive`` alone cannot place a vector of
``(audio_level, time_of_drive)``. :func:`attribute_mismatch` says what differs and how to
proceed; :func:`extend_map` and :func:`extend_store` add a new attribute to a learned map so
its votes are kept (``affecta map extend``).

Extending writes a **new** state directory, holding the extended map as its first snapshot,
and leaves the old one untouched: the store's rule that a map is rebuilt from its first
snapshot plus its event log cannot hold across a change of dimensions inside one log, and the
old directory stays the full record (every measurement and vote) of what was learned.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.config import Config, ConfigError, config_to_dict
from app.context_map import ContextMap
from app.plugins import Plugins
from app.sampling import DEFAULT_BUDGET_S, Attribute, Unavailable, attribute_of
from app.store import Store, StoreError, make_directory, store_path

log = logging.getLogger(__name__)


def new_map_factory(config: Config, plugins: Plugins) -> Callable[[], ContextMap]:
    """What :meth:`app.memory.Memory.open` needs: a fresh map of the enabled attributes."""
    dims = plugins.dimensions
    weights = plugins.weights
    if not dims:
        raise ConfigError(
            config.source,
            "attributes",
            "no attribute is enabled: a map needs at least one ([attributes.NAME] enabled = true)",
        )
    if not any(w > 0 for w in weights):
        raise ConfigError(
            config.source,
            "attributes",
            "every enabled attribute has weight 0: nothing would tell rooms apart "
            "(give one [attributes.NAME] weight > 0)",
        )

    def factory() -> ContextMap:
        return ContextMap(
            rows=config.map.rows,
            cols=config.map.cols,
            n_attributes=len(dims),
            weights=weights,
            learning_rate=config.map.learning_rate,
            seed=config.map.seed,
            radius=config.map.radius,
            attributes=dims,
        )

    return factory


@dataclass(frozen=True)
class AttributeMismatch:
    """How a stored map's dimensions differ from the configured ones."""

    stored: tuple[str, ...]
    expected: tuple[str, ...]
    #: Attribute names (not dimensions) the config has and the map lacks, and vice versa.
    added: tuple[str, ...]
    removed: tuple[str, ...]
    #: Same dimensions, other order (only possible if a map was written by other code).
    reordered: bool
    #: Attributes in both whose dimensions differ (a plugin upgrade renamed them).
    changed: tuple[str, ...] = ()

    def message(self, state_dir: str | os.PathLike[str] | None = None) -> str:
        """What differs and what to do about it, as a person reads it."""
        where = f" in {state_dir}" if state_dir is not None else ""
        state = os.fspath(state_dir) if state_dir is not None else "DIR"
        lines = [
            f"the stored map{where} has the attributes {list(self.stored)}, "
            f"but the config measures {list(self.expected)}."
        ]
        for name in self.changed:
            lines.append(
                f"  - {name}'s dimensions changed (the plugin was upgraded?): the map's "
                f"{[d for d in self.stored if attribute_of(d) == name]} are not the "
                f"{[d for d in self.expected if attribute_of(d) == name]} measured now. Go "
                f"back to the plugin version the map learned with; or disable it "
                f"([attributes.{name}] enabled = false) to go on with it missing; or start a "
                "new map in another state directory."
            )
        new = [name for name in self.added if name not in self.changed]
        if new:  # (all in one command: each alone would give a directory lacking the others)
            adding = " ".join(f"--attribute {n}" for n in new)
            lines.append(
                f"  - {' and '.join(new)} {'is' if len(new) == 1 else 'are'} new: keep what the "
                f"map learned and add {'it' if len(new) == 1 else 'them'} with "
                f"`affecta map extend --state {state} {adding} --to NEWDIR`, "
                f"then run with --state NEWDIR; or disable "
                + ", ".join(f"[attributes.{n}] enabled = false" for n in new)
                + "."
            )
        for name in self.removed:
            if name in self.changed:
                continue
            lines.append(
                f"  - {name} is in the map but not measured now: enable it again "
                f"([attributes.{name}] enabled = true, and install its plugin if it is "
                f"missing), or start a new map in another state directory."
            )
        if self.reordered and not (self.added or self.removed):
            lines.append("  - the same attributes in another order: start a new map.")
        return "\n".join(lines)


def attribute_mismatch(stored: Sequence[str], expected: Sequence[str]) -> AttributeMismatch | None:
    """None when the dimension names agree exactly; else how they differ."""
    s, e = tuple(stored), tuple(expected)
    if s == e:
        return None
    s_attrs = list(dict.fromkeys(attribute_of(d) for d in s))
    e_attrs = list(dict.fromkeys(attribute_of(d) for d in e))
    added = tuple(a for a in e_attrs if a not in s_attrs)
    removed = tuple(a for a in s_attrs if a not in e_attrs)
    # an attribute whose dimensions changed (a plugin update) counts as removed and added
    changed = tuple(
        a
        for a in e_attrs
        if a in s_attrs
        and [d for d in s if attribute_of(d) == a] != [d for d in e if attribute_of(d) == a]
    )
    return AttributeMismatch(
        stored=s,
        expected=e,
        added=added + changed,
        removed=removed + changed,
        reordered=sorted(s) == sorted(e),
        changed=changed,
    )


class MapLayoutError(StoreError):
    """A stored map's dimensions are not the configured attributes' (see its message)."""

    def __init__(self, mismatch: AttributeMismatch, state_dir: str | os.PathLike[str]) -> None:
        self.mismatch = mismatch
        super().__init__(mismatch.message(state_dir))


def layout_attributes(layout: tuple[Sequence[str], Sequence[float]] | None) -> set[str]:
    """The attribute names of a stored map's dimensions (``room_colour`` for
    ``room_colour.cos``); empty without a map. What an unclaimed config section is judged by."""
    return set() if layout is None else {attribute_of(dim) for dim in layout[0]}


def with_unavailable_stand_ins(
    plugins: Plugins, layout: tuple[Sequence[str], Sequence[float]] | None
) -> Plugins:
    """``plugins``, with a stand-in for each attribute the stored map (``layout``: its
    dimension names and weights, :meth:`Store.map_layout`) has and no enabled attribute
    measures now.

    A plugin that fails to load after a robot learned with it (an upgrade gone wrong, a
    missing dependency), or an attribute disabled in the config, must not keep the robot from
    starting: the attribute is then missing in every measurement (:class:`Unavailable`), as a
    failing sampler's is for one sample, the map leaves it out of the distance and keeps its
    layout, and a warning says why. Measuring it again needs nothing else: the same map goes on
    with it.
    """
    if layout is None:
        return plugins
    dims, weights = layout
    measured = {a.name for a in plugins.enabled}
    groups: dict[str, list[tuple[str, float]]] = {}
    for dim, weight in zip(dims, weights, strict=True):
        groups.setdefault(attribute_of(dim), []).append((dim, float(weight)))
    failed = ", ".join(p.name for p in plugins.plugins if not p.loaded or p.errors)
    attributes = dict(plugins.attributes)
    for name, members in groups.items():
        if name in measured:
            continue
        subs = tuple(dim.split(".", 1)[1] for dim, _ in members if "." in dim)
        if subs and len(subs) != len(members):
            continue  # not a layout this app writes: the mismatch check reports it
        if name in plugins.attributes:
            reason = (
                f"disabled (by [attributes.{name}] enabled = false, or by its plugin's default: "
                f"enabled = true measures it)"
            )
        else:
            reason = "no loaded plugin provides it" + (
                f" (plugins with errors: {failed}; `affecta plugins` says why)" if failed else ""
            )
        log.warning(
            "the stored map's attribute %s is not measured now (%s): it is missing in every "
            "measurement until it is measured again; the robot goes on with the others",
            name,
            reason,
        )
        attributes[name] = Attribute(
            sampler=Unavailable(name, subs, reason),
            plugin="(unavailable)",
            name=name,
            unit="",
            dimensions=subs,
            bounds=((0.0, 1.0),) * len(members),
            weight=members[0][1],
            enabled=True,
            budget_s=DEFAULT_BUDGET_S,
        )
    ordered = {name: attributes[name] for name in sorted(attributes)}
    return dataclasses.replace(plugins, attributes=ordered)


def require_something_measured(plugins: Plugins, config: Config) -> None:
    """ConfigError when a stored map's stand-ins leave nothing with a weight to measure: the
    robot would measure nothing the map's distance uses, round after round. Says which of the
    map's attributes are missing and why, so the fix is the right one."""
    real = [a for a in plugins.enabled if not isinstance(a.sampler, Unavailable) and a.weight > 0]
    if real:
        return
    missing = [
        f"{a.name} ({a.sampler.reason})"
        for a in plugins.enabled
        if isinstance(a.sampler, Unavailable)
    ]
    raise ConfigError(
        config.source,
        "attributes",
        "nothing with a weight is measured now"
        + (f": the stored map's {', '.join(missing)} cannot be" if missing else "")
        + "; bring the plugin back, enable an attribute the map has with a weight > 0, or "
        "start a new map in another state directory",
    )


def measured_record(
    attributes: Sequence[Attribute], previous: Mapping[str, Any] | None
) -> dict[str, Any]:
    """What a run stores of how it measures each attribute (``runs.config["measured"]``): the
    plugin, unit and bounds, which a map's learned vectors depend on and its layout does not
    record. An attribute that is missing this run keeps its previous entry, so a run with a
    broken plugin does not make the next one forget how it was measured."""
    out: dict[str, Any] = {}
    for a in attributes:
        if isinstance(a.sampler, Unavailable):
            if previous is not None and a.name in previous:
                out[a.name] = previous[a.name]
            continue
        out[a.name] = {
            "plugin": a.plugin,
            "code": _code_of(a.sampler),
            "unit": a.unit,
            "bounds": [list(b) for b in a.bounds],
        }
    return out


class MapNormalisationError(StoreError):
    """An attribute the map learned is normalised differently now (its bounds or unit): the
    map's vectors and the new measurements would not be the same numbers."""


def check_measured_like_before(
    attributes: Sequence[Attribute],
    previous: Mapping[str, Any] | None,
    state_dir: str | os.PathLike[str],
) -> list[str]:
    """Refuse a change of bounds or unit of an attribute the stored map learned (the weights
    are checked with the map itself); a change of the plugin or code that measures it is a
    warning, logged and returned (``affecta doctor`` shows it): it may be an upgrade that
    moved its code, or another distribution's plugin of the same name measuring otherwise."""
    if not previous:
        return []
    problems = []
    changed = []
    for a in attributes:
        before = previous.get(a.name)
        if isinstance(a.sampler, Unavailable) or not isinstance(before, dict):
            continue
        bounds = [list(b) for b in a.bounds]
        if before.get("unit") != a.unit:  # (no bounds can make other units the same numbers)
            problems.append(
                f"  - {a.name}: the map learned it in {before.get('unit')!r} (plugin "
                f"{before.get('plugin')!r}), the robot now measures it in {a.unit!r} (plugin "
                f"{a.plugin!r}): go back to the plugin that measured it; or disable it "
                f"([attributes.{a.name}] enabled = false) to go on with it missing; or start "
                "a new map in another state directory"
            )
        elif before.get("bounds") != bounds:
            shown = _one_pair_if_same(before.get("bounds"))
            problems.append(
                f"  - {a.name}: the map learned it in {before.get('unit')!r} normalised over "
                f"{shown}, the robot now measures it in {a.unit!r} over "
                f"{a.display_bounds}: set [attributes.{a.name}] bounds = {shown} to go on with "
                "this map, or start a new map in another state directory"
            )
        elif before.get("plugin") != a.plugin or before.get("code", _code_of(a.sampler)) != (
            _code_of(a.sampler)
        ):
            changed.append(
                f"attribute {a.name} was measured by plugin {before.get('plugin')!r} "
                f"({before.get('code', '?')}) when the map learned it, now by {a.plugin!r} "
                f"({_code_of(a.sampler)}): if that is not the same measurement, its readings "
                "and the map's do not mix"
            )
            log.warning("%s", changed[-1])
    if problems:
        raise MapNormalisationError(
            f"the stored map in {os.fspath(state_dir)} would be mixed with other numbers:\n"
            + "\n".join(problems)
        )
    return changed


def _code_of(sampler: Any) -> str:
    """Which code measures an attribute: its sampler's class, by module and name."""
    cls = type(sampler)
    return f"{cls.__module__}.{cls.__qualname__}"


def _one_pair_if_same(bounds: Any) -> Any:
    """Stored bounds as the config writes them: one pair when every dimension has the same."""
    if isinstance(bounds, list) and bounds and all(b == bounds[0] for b in bounds):
        return bounds[0]
    return bounds


def check_stored_map(store: Store, plugins: Plugins, state_dir: str | os.PathLike[str]) -> None:
    """Raise :class:`MapLayoutError` if ``store`` holds a map of other attributes.

    Call it before :meth:`app.memory.Memory.open`, whose own check reports the difference
    but cannot know about plugins and ``affecta map extend``.
    """
    stored = store.map_attributes()
    if stored is None:
        return
    mismatch = attribute_mismatch(stored, plugins.dimensions)
    if mismatch is not None:
        raise MapLayoutError(mismatch, state_dir)


def extend_map(
    cm: ContextMap,
    name: str | Sequence[str],
    weight: float,
    fill: float | Sequence[float] | None = None,
    *,
    index: int | None = None,
    seed: int | None = None,
) -> ContextMap:
    """A copy of ``cm`` with new dimension(s) ``name`` added; ``cm`` is left as it was.

    Every node keeps its vector in the old dimensions and its vote statistics (what the map
    has learned about behaviours stays); in the new dimensions each node gets ``fill`` (a
    value in [0, 1], or one per new dimension), or with ``fill=None`` a uniform random value
    in [0, 1) as a fresh map starts (seeded by ``seed``), so measurements of the new attribute
    spread over the grid instead of all landing on one tie. ``weight`` (>= 0) is the new
    dimensions' weight; ``index`` is where they go (default: after the last).
    """
    names = (name,) if isinstance(name, str) else tuple(name)
    if not names or any(not isinstance(n, str) or not n for n in names):
        raise ValueError(f"extend_map needs one or more dimension names, got {name!r}")
    clash = [n for n in names if n in cm.attributes]
    if clash:
        raise ValueError(f"the map already has the attribute(s) {clash}")
    has = sorted({attribute_of(n) for n in names} & {attribute_of(d) for d in cm.attributes})
    if has:  # (an attribute whose dimensions were renamed: two copies could never be measured)
        raise ValueError(
            f"the map already has the attribute(s) {has}, with other dimensions: a map "
            "measures an attribute once; go back to the plugin version it learned with, or "
            "start a new map"
        )
    if isinstance(weight, bool) or not isinstance(weight, int | float):
        raise ValueError(f"weight must be a number, got {weight!r}")
    if not (math.isfinite(weight) and weight >= 0):
        raise ValueError(f"weight must be finite and >= 0, got {weight!r}")
    k = len(names)
    at = cm.n_attributes if index is None else index
    if not 0 <= at <= cm.n_attributes:
        raise ValueError(f"index must be in 0..{cm.n_attributes}, got {index}")

    if fill is None:
        rng = np.random.default_rng(seed)
        new_values = rng.random((cm.rows, cm.cols, k))
    else:
        values = np.broadcast_to(np.asarray(fill, dtype=np.float64), (k,)).copy()
        if not np.all((values >= 0) & (values <= 1)):
            raise ValueError(f"fill must be in [0, 1], got {fill!r}")
        new_values = np.broadcast_to(values, (cm.rows, cm.cols, k))

    arrays = cm.to_arrays()
    arrays["shape"] = np.array([cm.rows, cm.cols, cm.n_attributes + k, cm.n_behaviors])
    arrays["weights"] = np.insert(cm.weights, at, [float(weight)] * k)
    attrs = list(cm.attributes)
    arrays["attributes"] = np.array(attrs[:at] + list(names) + attrs[at:], dtype=np.str_)
    arrays["vectors"] = np.concatenate(
        [cm.vectors[:, :, :at], new_values, cm.vectors[:, :, at:]], axis=2
    )
    return ContextMap.from_arrays(arrays, source="the extended map")


def insertion_index(stored: Sequence[str], new: Sequence[str], expected: Sequence[str]) -> int:
    """Where ``new`` dimensions go so that the result follows ``expected``'s order."""
    position = {d: i for i, d in enumerate(expected)}
    first = position.get(new[0], len(expected)) if new else len(expected)
    return sum(1 for d in stored if position.get(d, -1) < first)


def extend_store(
    source_dir: str | os.PathLike[str],
    target_dir: str | os.PathLike[str],
    attribute: Attribute | Sequence[Attribute],
    expected: Sequence[str],
    *,
    config: Config,
    fill: float | None = None,
    seed: int | None = None,
) -> ContextMap:
    """Copy the map in ``source_dir``, extended with ``attribute`` (one, or several at once),
    to a new ``target_dir``.

    ``source_dir`` is only read. ``target_dir`` must not hold a store yet; it gets the
    extended map as its first snapshot, and a run recording where it came from. Returns the
    extended map. Each new attribute goes where ``expected`` (the order a run will want) puts
    it; with a random fill, each gets its own draw from ``seed``.
    """
    adding = [attribute] if isinstance(attribute, Attribute) else list(attribute)
    names = [a.name for a in adding]
    if not adding or len(set(names)) != len(names):
        raise ValueError(f"extend the map with one or more different attributes, got {names}")
    src, dst = store_path(source_dir), store_path(target_dir)
    if not src.is_file():
        raise StoreError(f"no store in {source_dir}")
    if dst.exists() and dst.stat().st_size > 0:
        raise StoreError(f"{target_dir} already holds a store; extend into a new directory")
    # (realpath, not Path.resolve: a symlink loop is for the mkdir below to name, not a crash)
    if os.path.realpath(source_dir) == os.path.realpath(target_dir):
        raise StoreError("the new state directory must differ from the old one")
    with Store.open(src, create=False, readonly=True) as store:
        store.check_initial_snapshot()  # (damaged, which "no map yet" would hide)
        if not store.has_map():
            raise StoreError(f"the store {src} holds no map yet: nothing to extend")
        cm = store.latest_map()
        measured = dict(store.latest_measured() or {})
        table = store.latest_behavior_table()
        votes = store.votes_held()
    extended = cm
    for i, a in enumerate(adding):
        at = insertion_index(extended.attributes, a.map_dimensions, expected)
        draw = None if seed is None else seed + i
        extended = extend_map(extended, a.map_dimensions, a.weight, fill, index=at, seed=draw)
    try:
        make_directory(Path(target_dir))
    except OSError as exc:  # (a file in its way, under a file, a symlink loop, ...)
        raise StoreError(
            f"{target_dir}: cannot make the new state directory ({exc.strerror or exc})"
        ) from None
    with Store.open(dst) as out:
        run = out.start_run(
            mode="extend",
            config={
                "extended_from": os.fspath(Path(source_dir).resolve()),
                "attribute": ", ".join(names),
                "attributes": names,
                "fill": fill,
                "config": config_to_dict(config),
                # how the kept dimensions were measured, and the new ones will be: the next run
                # checks their bounds against these, as it would in the old directory
                "measured": {**measured, **measured_record(adding, None)},
                # what the map's copied votes were given for: the next run is held to it
                **({"behavior_table": table} if table is not None else {}),
                "votes_carried": votes,
            },
        )
        out.add_snapshot(extended)
        out.end_run(run, "extended")
    log.info("extended the map of %s with %s into %s", source_dir, ", ".join(names), target_dir)
    return extended


__all__ = [
    "AttributeMismatch",
    "MapLayoutError",
    "MapNormalisationError",
    "attribute_mismatch",
    "check_measured_like_before",
    "check_stored_map",
    "extend_map",
    "extend_store",
    "insertion_index",
    "layout_attributes",
    "measured_record",
    "new_map_factory",
    "require_something_measured",
    "with_unavailable_stand_ins",
]
