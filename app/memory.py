"""The context map and its journal together: the only way the app changes the map.

The rule is *journal first*: every measurement, vote and map change is committed to the
:class:`~app.store.Store` (durably: WAL with ``synchronous=FULL``) before it is applied to the
live map and before the caller is told it happened. So:

* a crash before the commit leaves no trace (not in the store, and the live map is gone with
  the process);
* a crash after the commit but before the map changed in memory loses nothing, because the
  next start replays the committed event (:meth:`Store.latest_map`);
* whatever is applied to the live map is exactly what replay applies, so the live map always
  equals the map rebuilt from the log.

Inputs are fully checked (by :meth:`ContextMap.locate` and the vote rules) *before* the
transaction, so an application after a commit cannot fail on bad input.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from app.clock import Clock
from app.context_map import ContextMap
from app.sampling import attribute_of
from app.store import Store, StoreError, encode_raw

log = logging.getLogger(__name__)

Node = tuple[int, int]


class MapMismatchError(StoreError):
    """The stored map is not the map the caller expects (other attributes, shape, ...)."""


class Memory:
    """A :class:`ContextMap` journaled in a :class:`Store`. Make one with :meth:`open`.

    Read the map through :attr:`map`, but change it only through :meth:`observe` and
    :meth:`record_interaction`, or the journal and the map part ways. Thread-safe: one lock
    serialises the journal-then-apply steps.
    """

    def __init__(
        self,
        store: Store,
        cm: ContextMap,
        *,
        run_id: int,
        clock: Clock,
        snapshot_every: int,
        wall: Callable[[], float],
        events_since_snapshot: int,
    ) -> None:
        if snapshot_every < 1:
            raise ValueError(f"snapshot_every must be >= 1, got {snapshot_every}")
        self._store = store
        self._cm = cm
        self._run_id = run_id
        self._clock = clock
        self._snapshot_every = snapshot_every
        self._wall = wall
        self._since_snapshot = events_since_snapshot
        self._lock = threading.RLock()
        self._closed = False
        #: Interactions, and votes among them, this memory recorded (whichever behaviour
        #: recorded them: Learn, or a performance that gave its round up).
        self.interactions_recorded = 0
        self.votes_recorded = 0

    @classmethod
    def open(
        cls,
        store: Store,
        *,
        new_map_factory: Callable[[], ContextMap],
        run_id: int | Callable[[], int],
        clock: Clock,
        snapshot_every: int = 50,
        wall: Callable[[], float] = time.time,
    ) -> Memory:
        """Resume the map held by ``store``, or start one from ``new_map_factory``.

        The factory also says what map the caller expects: when resuming, a stored map with
        other attribute names, grid shape, behaviour count, weights, learning rate or radius
        raises :class:`MapMismatchError` naming each difference. ``run_id`` is from
        :meth:`Store.start_run`, or a function that starts the run and returns its id,
        called only once the stored map has been accepted (so a store refused here gets no
        run recorded for an attempt that never ran); ``clock`` gives the monotonic (or
        virtual) time recorded with each row; ``snapshot_every`` is
        ``StoreConfig.snapshot_every``.
        """
        expected = new_map_factory()
        store.check_initial_snapshot()
        if store.has_map():
            cm = store.latest_map()
            differences = map_differences(cm, expected)
            if differences:
                raise MapMismatchError(
                    f"{store.path}: the stored map differs from the configured one: "
                    + "; ".join(differences)
                    + ". Start a new state dir (--state DIR), or change the config back"
                )
            since = store.events_since_snapshot()
            log.info("resumed map from %s (%d events after the last snapshot)", store.path, since)
        else:
            cm = expected
            store.add_snapshot(cm, wall=wall())
            since = 0
            log.info("started a new map in %s", store.path)
        return cls(
            store,
            cm,
            run_id=run_id if isinstance(run_id, int) else run_id(),
            clock=clock,
            snapshot_every=snapshot_every,
            wall=wall,
            events_since_snapshot=since,
        )

    # ---- reading ---------------------------------------------------------------------------

    @property
    def map(self) -> ContextMap:
        """The live map. Read it; never change it directly."""
        return self._cm

    @property
    def store(self) -> Store:
        return self._store

    @property
    def run_id(self) -> int:
        return self._run_id

    # ---- the two ways the map changes ------------------------------------------------------

    def observe(
        self,
        raw: Mapping[str, float | None],
        x: ArrayLike,
        *,
        learn: bool,
        mode: str,
        room: str | None = None,
    ) -> Node:
        """Record a measurement and, with ``learn``, move the map toward it; return its node.

        ``raw`` holds the readings by attribute (None = not measured); ``x`` the normalised
        vector (NaN = missing). The node is the best match *before* any update, which is also
        the node the update moves. One transaction holds the measurement and its update event.
        """
        with self._lock:
            self._check_open()
            vector = np.array(x, dtype=np.float64)
            encode_raw(raw)  # reject bad readings before anything is written
            _check_label("mode", mode)
            node = self._cm.locate(vector)  # checks the vector; changes nothing
            wall, mono = self._wall(), self._clock.now()
            with self._store.transaction():
                seq = self._store.add_update_event(vector) if learn else None
                self._store.add_measurement(
                    run_id=self._run_id,
                    wall=wall,
                    mono=mono,
                    mode=mode,
                    room=room,
                    raw=raw,
                    vector=vector,
                    node=node,
                    event_seq=seq,
                )
            if learn:
                moved = self._cm.update(vector)
                if moved != node:  # locate and update disagree: a bug in ContextMap
                    raise RuntimeError(
                        f"ContextMap.update moved {moved} but locate chose {node} for {vector}"
                    )
                self._after_event()
            return node

    def record_interaction(
        self,
        node: Node,
        shown: tuple[int, int],
        winner: int | None,
        *,
        source: str,
        strategy: str,
        person: str | None = None,
        room: str | None = None,
        interrupted: int = 0,
    ) -> int:
        """Record two behaviours shown at ``node`` (in the order performed) and the vote.

        ``winner`` is the preferred *behaviour* (one of ``shown``), or None when nobody voted:
        then only the interaction is recorded and the map is left alone. Returns the
        interaction id. The row and the vote event are one transaction. ``interrupted``: how
        many performances of the pair the safety guard broke off before the question (each was
        shown again from its start).
        """
        with self._lock:
            self._check_open()
            node, shown, winner = self._check_interaction(node, shown, winner)
            _check_label("source", source)
            _check_label("strategy", strategy)
            if isinstance(interrupted, bool) or not isinstance(interrupted, int) or interrupted < 0:
                raise ValueError(f"interrupted must be a count >= 0, got {interrupted!r}")
            loser = None
            if winner is not None:
                loser = shown[1] if winner == shown[0] else shown[0]
            wall, mono = self._wall(), self._clock.now()
            with self._store.transaction():
                seq = None
                if winner is not None and loser is not None:
                    seq = self._store.add_vote_event(node, winner, loser)
                interaction_id = self._store.add_interaction(
                    run_id=self._run_id,
                    wall=wall,
                    mono=mono,
                    node=node,
                    shown=shown,
                    winner=winner,
                    source=source,
                    strategy=strategy,
                    person=person,
                    room=room,
                    event_seq=seq,
                    interrupted=interrupted,
                )
            self.interactions_recorded += 1
            if winner is not None and loser is not None:
                self.votes_recorded += 1
                self._cm.record_vote(node, winner, loser)
                self._after_event()
            return interaction_id

    def _check_interaction(
        self, node: Any, shown: Any, winner: Any
    ) -> tuple[Node, tuple[int, int], int | None]:
        cm = self._cm
        r, c = cm.check_node(node)
        try:
            first, second = shown
        except (TypeError, ValueError):
            raise ValueError(f"shown must be the two behaviours performed, got {shown!r}") from None
        pair = (_behavior(first, cm.n_behaviors), _behavior(second, cm.n_behaviors))
        if pair[0] == pair[1]:
            raise ValueError(f"the two behaviours shown must differ, both are {pair[0]}")
        if winner is not None:
            winner = _behavior(winner, cm.n_behaviors)
            if winner not in pair:
                raise ValueError(f"the winner {winner} is not one of the behaviours shown {pair}")
        return (r, c), pair, winner

    # ---- snapshots and closing -------------------------------------------------------------

    def _after_event(self) -> None:
        self._since_snapshot += 1
        if self._since_snapshot >= self._snapshot_every:
            try:
                self.snapshot()
            except StoreError:
                # The event itself is committed and applied; a snapshot only speeds up the next
                # start. Log it and retry after the next event (which will itself fail loudly
                # if the disk stays full).
                log.exception("could not write a map snapshot; will retry")

    def snapshot(self) -> None:
        """Write a snapshot of the live map now (it matches the newest event)."""
        with self._lock:
            self._check_open()
            self._store.add_snapshot(self._cm, wall=self._wall())
            self._since_snapshot = 0

    def end_run(self, reason: str) -> None:
        """Record that this memory's run ended cleanly, and why (a killed one records no end)."""
        with self._lock:
            self._check_open()
            self._store.end_run(self._run_id, reason, wall=self._wall())

    def close(self) -> None:
        """Write a final snapshot (if anything changed since the last one) and close the store."""
        with self._lock:
            if self._closed:
                return
            try:
                if self._since_snapshot:
                    self.snapshot()
            finally:
                self._closed = True
                self._store.close()

    def __enter__(self) -> Memory:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise StoreError(f"{self._store.path}: this memory is closed")


def map_differences(stored: ContextMap, expected: ContextMap) -> list[str]:
    """What structurally differs between two maps (not their learned contents)."""
    out: list[str] = []
    if stored.attributes != expected.attributes:
        out.append(
            f"attributes are {list(stored.attributes)}, expected {list(expected.attributes)}"
        )
    if stored.shape != expected.shape:
        out.append(f"grid is {stored.rows}x{stored.cols}, expected {expected.rows}x{expected.cols}")
    if stored.n_behaviors != expected.n_behaviors:
        out.append(f"{stored.n_behaviors} behaviours, expected {expected.n_behaviors}")
    if stored.attributes == expected.attributes and stored.weights.shape == expected.weights.shape:
        out.extend(
            weight_differences(
                stored.attributes, stored.weights.tolist(), expected.weights.tolist()
            )
        )
    elif stored.weights.shape != expected.weights.shape or not np.array_equal(
        stored.weights, expected.weights
    ):
        out.append(f"weights are {stored.weights.tolist()}, expected {expected.weights.tolist()}")
    if stored.learning_rate != expected.learning_rate:
        out.append(f"learning rate is {stored.learning_rate}, expected {expected.learning_rate}")
    if stored.radius != expected.radius:
        out.append(f"radius is {stored.radius}, expected {expected.radius}")
    return out


def weight_differences(
    dimensions: Sequence[str], stored: Sequence[float], configured: Sequence[float]
) -> list[str]:
    """Each attribute whose weight differs between the stored map and the config, named with
    the line that puts the map's back (a config edit, or a plugin release with a new default
    weight, otherwise only showed two lists of numbers).

    ``dimensions`` are the map's (an attribute of several has ``NAME.PART`` ones, one weight).
    """
    out: list[str] = []
    said: set[str] = set()
    for dim, was, now in zip(dimensions, stored, configured, strict=True):
        attribute = attribute_of(dim)
        if float(was) == float(now) or attribute in said:
            continue
        said.add(attribute)
        out.append(
            f"{attribute} has weight {float(was):g} in the stored map, {float(now):g} "
            f"configured (set [attributes.{attribute}] weight = {float(was)!r} to go on with "
            "this map)"
        )
    return out


def _behavior(value: Any, n_behaviors: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"a behaviour is an index 0..{n_behaviors - 1}, got {value!r}")
    if not 0 <= value < n_behaviors:
        raise ValueError(f"behaviour {value} is out of range 0..{n_behaviors - 1}")
    return int(value)


def _check_label(what: str, value: Any) -> None:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what} must be a non-empty string, got {value!r}")


__all__ = ["MapMismatchError", "Memory", "map_differences", "weight_differences"]
