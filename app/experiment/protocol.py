"""The paper's protocol ("Experimental setup") run on the simulated robot, phase by phase.

Every phase is a session of the real robot loop (:class:`app.runtime.Runtime`: the real tree
of the phase's mode, the real driver talking to the simulated Create 2, the real plugins and
learning strategy), all sessions sharing one state directory, so the map and the votes carry
over exactly as they do on the robot when it is carried from room to room:

1. **Phase one** (``explore`` tree): the 6x5 m room, then the 2x3 m room, each until the robot
   has taken :attr:`Protocol.explore_samples` samples (a sample is the time-of-drive plugin's
   mean of 3 successful runs).
2. **Phase two** (``train`` tree): in each training room :attr:`Protocol.participants_per_room`
   participants, one after another, each staying for
   :attr:`Protocol.interactions_per_participant` complete interactions (measure, locate, show
   two behaviours, ask, learn); the next arrives a few seconds after one leaves.
3. **Validation** (``validate`` tree): the unseen 4x4 m room; :attr:`Protocol.validation_attempts`
   attempts, each averaging ``[tree] validate_samples`` (3) samples, locating the node (the map
   is not changed) and performing the node's best behaviour. The robot's pick is the majority
   of the attempts' picks (all different: the last attempt's). Then
   :attr:`Protocol.observers` simulated observers each compare the pick with one of the other
   behaviours (uniformly chosen) and the exact one-sided binomial test is applied.

Why these readings of the paper (counts, the 96 measurements, the pick) is in
``docs/experiment.md``. Nothing here short-cuts the robot: the counts are those the store
records, and :func:`run_protocol` fails (:class:`ProtocolError`) rather than report a protocol
that did not complete.
"""

from __future__ import annotations

import dataclasses
import logging
import random
import shutil
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import py_trees

from app.config import AttributeConfig, Config, LearningConfig
from app.learning import BestRule, make_strategy
from app.sim.people import PreferenceModel, SimPerson
from app.sim.room import room_from_label
from app.stats import binomial_test, binomial_test_normal

log = logging.getLogger(__name__)

#: The attribute the paper measured, the only one the experiment enables.
PAPER_ATTRIBUTE = "time_of_drive"
#: Significance level of the validation's one-sided binomial test.
ALPHA = 0.05


class ProtocolError(RuntimeError):
    """The protocol could not be completed (a phase did not reach its counts in time)."""


@dataclass(frozen=True)
class Protocol:
    """The counts of the paper's protocol (defaults) or a reduced one for tests."""

    large_room: str = "6x5"
    small_room: str = "2x3"
    validation_room: str = "4x4"
    #: Phase one: samples taken in each training room (2 x 12 = 24; with phase two's 72 the
    #: paper's 96 measurements of training).
    explore_samples: int = 12
    #: Phase two: participants per training room (2 x 3 = the paper's 6).
    participants_per_room: int = 3
    #: Phase two: interactions each participant stays for (6 x 12 = the paper's 72).
    interactions_per_participant: int = 12
    #: Validation: attempts to locate the unseen room (each averages validate_samples samples).
    validation_attempts: int = 3
    #: Validation: observers comparing the robot's pick with another behaviour.
    observers: int = 90
    #: Mean seconds between one participant leaving and the next arriving (exponential).
    participant_gap_s: float = 5.0
    #: Backstop: the most simulated seconds one session may take before ProtocolError.
    max_session_s: float = 6 * 3600.0

    def __post_init__(self) -> None:
        for name in (
            "explore_samples",
            "participants_per_room",
            "interactions_per_participant",
            "validation_attempts",
            "observers",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"Protocol.{name} must be an integer >= 1, got {value!r}")
        if self.participant_gap_s < 0 or not self.max_session_s > 0:
            raise ValueError("participant_gap_s must be >= 0 and max_session_s > 0")
        rooms = (self.large_room, self.small_room, self.validation_room)
        for label in rooms:
            room_from_label(label)  # a bad label is a ValueError naming it
        if len(set(rooms)) != 3:
            raise ValueError(f"the three rooms must differ, got {rooms}")

    @classmethod
    def reduced(cls) -> Protocol:
        """A short protocol with every phase present (for tests): 2+2 samples, 2x1x3
        interactions, 1 validation attempt, 90 observers."""
        return cls(
            explore_samples=2,
            participants_per_room=1,
            interactions_per_participant=3,
            validation_attempts=1,
        )

    @property
    def interactions(self) -> int:
        """Interactions of phase two (72)."""
        return 2 * self.participants_per_room * self.interactions_per_participant

    @property
    def training_measurements(self) -> int:
        """Measurements of both training phases (96): one per sample, one per interaction."""
        return 2 * self.explore_samples + self.interactions

    @property
    def participants(self) -> int:
        return 2 * self.participants_per_room


# --------------------------------------------------------------------------------------------
# The experiment's config


def experiment_config(seed: int, strategy: str, base: Config | None = None) -> Config:
    """``base`` (default: the defaults) made into the experiment's config.

    Everything simulated and seeded from ``seed``; the learning strategy ``strategy``; only
    the paper's attribute (time of drive) enabled, every other loaded plugin's off; no web
    server; no transition log (a per-tick file the experiment does not read).
    """
    from app.learning import STRATEGIES
    from app.plugins import load_plugins

    if strategy not in STRATEGIES:
        known = ", ".join(sorted(STRATEGIES))
        raise ValueError(f"unknown learning strategy {strategy!r} (known: {known})")
    base = base if base is not None else Config()
    r = dataclasses.replace
    attributes = dict(base.attributes)
    for name in load_plugins(base).attributes:
        current = attributes.get(name, AttributeConfig())
        attributes[name] = r(current, enabled=name == PAPER_ATTRIBUTE)
    return r(
        base,
        robot=r(base.robot, backend="sim", sim=r(base.robot.sim, seed=seed)),
        voice=r(base.voice, backend="sim"),
        camera=r(base.camera, backend="sim"),
        microphone=r(base.microphone, backend="sim"),
        antenna=r(base.antenna, backend="sim"),
        face=r(base.face, backend="sim"),
        web=r(base.web, enabled=False),
        attributes=attributes,
        map=r(base.map, seed=seed),
        learning=r(base.learning, strategy=strategy),
        runtime=r(base.runtime, seed=seed, transitions=False),
        sim=r(base.sim, seed=seed),
    )


# --------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True)
class Session:
    """One phase in one room: a run in the store."""

    phase: str  # "explore", "train" or "validate"
    room: str
    run_id: int
    sim_s: float
    wall_s: float
    measurements: int
    interactions: int
    votes: int
    rounds: int


@dataclass(frozen=True)
class Participant:
    """A simulated person of phase two (or the validation's stand-in for the camera)."""

    room: str
    run_id: int
    person_id: int
    offset: float
    arrives: float
    leaves: float


@dataclass(frozen=True)
class Attempt:
    """One validation attempt: where the averaged sample landed and what the robot picked."""

    node: tuple[int, int]
    time_of_drive: float | None
    pick: int | None


@dataclass(frozen=True)
class Observer:
    """One validation observer: which behaviour the pick was compared with, and the choice."""

    other: int
    offset: float
    preferred_pick: bool


@dataclass(frozen=True)
class Validation:
    room: str
    attempts: tuple[Attempt, ...]
    picked: int
    observers: tuple[Observer, ...]
    #: Samples averaged per attempt (``[tree] validate_samples``; the paper's 3).
    samples_per_attempt: int = 3

    @property
    def preferred(self) -> int:
        return sum(o.preferred_pick for o in self.observers)

    @property
    def p_value(self) -> float:
        """Exact one-sided binomial p (H0: observers prefer the pick half the time)."""
        return binomial_test(self.preferred, len(self.observers), 0.5, "greater")

    @property
    def p_value_normal(self) -> float:
        """The normal approximation with continuity correction (how the paper got .004204)."""
        return binomial_test_normal(self.preferred, len(self.observers), 0.5, "greater")

    @property
    def significant(self) -> bool:
        return self.p_value < ALPHA


@dataclass(frozen=True)
class ProtocolRun:
    """What :func:`run_protocol` did; the store in ``state_dir`` holds the full record."""

    seed: int
    strategy: str
    protocol: Protocol
    state_dir: Path
    sessions: tuple[Session, ...]
    participants: tuple[Participant, ...]
    validation: Validation
    model: PreferenceModel = field(default_factory=PreferenceModel)
    wall_s: float = 0.0
    #: The learning config the run trained with (its strategy and prior): what names a
    #: node's best behaviour in the run's figures, as it did for the robot.
    learning: LearningConfig = field(default_factory=LearningConfig)

    @property
    def sim_s(self) -> float:
        return sum(s.sim_s for s in self.sessions)

    def best_rule(self) -> BestRule:
        """The rule the robot named a node's best behaviour by in this run."""
        return make_strategy(self.learning).best


# --------------------------------------------------------------------------------------------
# The runner


def pick_of_attempts(picks: list[int | None]) -> int | None:
    """The majority of the attempts' picks; with no majority, the last attempt's pick.

    Attempts whose node had no votes (no pick) are left out; None when none picked.
    """
    made = [p for p in picks if p is not None]
    if not made:
        return None
    counts = Counter(made)
    top = max(counts.values())
    leaders = [p for p, n in counts.items() if n == top]
    if len(leaders) == 1:
        return leaders[0]
    return next(p for p in reversed(made) if p in leaders)


def simulate_observers(
    model: PreferenceModel,
    area_m2: float,
    picked: int,
    count: int,
    rng: np.random.Generator,
) -> tuple[Observer, ...]:
    """``count`` observers, each with a personal offset, comparing ``picked`` with a uniformly
    chosen other behaviour (as the paper's mTurk participants did with videos)."""
    others = [b for b in range(model.n_behaviors) if b != picked]
    out = []
    for _ in range(count):
        other = int(others[int(rng.integers(len(others)))])
        offset = float(rng.normal(0.0, model.person_sd))
        p = model.win_probability(area_m2, picked, other, offset)
        out.append(Observer(other, offset, bool(rng.random() < p)))
    return tuple(out)


class _Runner:
    """Runs the sessions of one protocol into one state directory."""

    def __init__(
        self,
        config: Config,
        protocol: Protocol,
        state_dir: Path,
        seed: int,
        progress: Callable[[str], None] | None,
    ) -> None:
        self.config = config
        self.protocol = protocol
        self.state_dir = state_dir
        self.seed = seed
        self.progress = progress
        self.sessions: list[Session] = []
        self.participants: list[Participant] = []
        self._seeds = np.random.SeedSequence(seed).spawn(8)
        self._next_seed = 0
        self._session_start = 0.0

    def continued(self, config: Config, state_dir: Path) -> _Runner:
        """A runner for ``config`` that goes on from where this one is, in ``state_dir``: a
        copy of this runner's store (closed between sessions) and of its sessions so far.
        The next session gets the seed this runner's next would have."""
        if self.participants:
            raise ProtocolError("only a runner that has met no participant can be continued")
        shutil.copytree(self.state_dir, state_dir, dirs_exist_ok=True)
        other = _Runner(config, self.protocol, state_dir, self.seed, self.progress)
        other.sessions = list(self.sessions)
        other._next_seed = self._next_seed
        return other

    def _world_seed(self) -> int:
        seq = self._seeds[self._next_seed]
        self._next_seed += 1
        return int(seq.generate_state(1)[0])

    def _session(
        self,
        mode: str,
        room: str,
        drive: Callable[[Any, Any], None],
    ) -> Any:
        """Open a runtime for ``mode`` in ``room``, let ``drive(rt, world)`` run it, record it."""
        from app.runtime import Runtime
        from app.sim.world import SimWorld

        py_trees.blackboard.Blackboard.clear()
        seed = self._world_seed()
        world = SimWorld(
            room,
            gap_s=self.protocol.participant_gap_s,
            stay_s=10 * self.protocol.max_session_s,  # people leave when the protocol says
            seed=seed,
        )
        t0 = time.perf_counter()
        # the tree's choices get the session's own seed too: with the experiment's one, every
        # session (each room) would replay the same pairs in the same order
        config = dataclasses.replace(
            self.config, runtime=dataclasses.replace(self.config.runtime, seed=seed)
        )
        rt = Runtime.open(config, mode, state_dir=self.state_dir, world=world)
        try:
            _seed_samplers(rt, seed)
            start = rt.counts
            start_t = self._session_start = rt.now
            drive(rt, world)
            end = rt.counts
            session = Session(
                phase=mode,
                room=room,
                run_id=rt.memory.run_id,
                sim_s=rt.now - start_t,
                wall_s=0.0,
                measurements=end.measurements - start.measurements,
                interactions=end.interactions - start.interactions,
                votes=end.votes - start.votes,
                rounds=end.rounds,
            )
            result = self._after(mode, rt)
        finally:
            rt.close()
        session = dataclasses.replace(session, wall_s=time.perf_counter() - t0)
        self.sessions.append(session)
        if self.progress is not None:
            self.progress(
                f"{mode} {room}: {session.measurements} measurements, "
                f"{session.interactions} interactions in {session.sim_s / 60:.1f} simulated "
                f"minutes ({session.wall_s:.1f} s)"
            )
        return result

    def _after(self, mode: str, rt: Any) -> Any:
        if mode != "validate":
            return None
        strategy = rt.services.strategy
        cm = rt.memory.map
        attempts = []
        for m in rt.memory.store.measurements(run_id=rt.memory.run_id):
            r, c = m.node
            pick = strategy.best(cm.wins[r, c], cm.votes[r, c])
            attempts.append(
                Attempt(
                    node=(int(r), int(c)),
                    time_of_drive=m.raw.get(PAPER_ATTRIBUTE),
                    pick=None if pick is None else int(pick),
                )
            )
        return attempts

    def _run_until(self, rt: Any, what: str, until: Callable[[Any], bool]) -> None:
        reason = rt.run(
            seconds=max(0.0, self.protocol.max_session_s - (rt.now - self._session_start)),
            until=until,
            handle_signals=False,
        )
        if reason != "until":
            raise ProtocolError(
                f"{rt.mode} in {rt.world.room_label}: {what} not reached within "
                f"{self.protocol.max_session_s / 3600:g} simulated hours (seed {self.seed})"
            )

    # ---- the phases ----------------------------------------------------------------------

    def explore(self, room: str) -> None:
        n = self.protocol.explore_samples

        def drive(rt: Any, world: Any) -> None:
            # an explore round is one sample, journaled: rounds count the measurements
            self._run_until(rt, f"{n} samples", _rounds_reached(n))

        self._session("explore", room, drive)

    def train(self, room: str) -> None:
        p = self.protocol

        def drive(rt: Any, world: Any) -> None:
            for k in range(p.participants_per_room):
                (person,) = world.add_people(1, start=rt.now)
                target = (k + 1) * p.interactions_per_participant
                self._run_until(rt, f"{target} interactions", _rounds_reached(target))
                self._leave(world, person, rt.now, rt.memory.run_id, room)

        self._session("train", room, drive)

    def _leave(self, world: Any, person: SimPerson, now: float, run_id: int, room: str) -> None:
        """``person`` leaves now (the schedule's people list is the world's record)."""
        people = world.schedule.people
        i = people.index(person)
        people[i] = dataclasses.replace(person, leaves=now)
        self.participants.append(
            Participant(room, run_id, person.person_id, person.offset, person.arrives, now)
        )

    def validate(self, room: str) -> list[Attempt]:
        n = self.protocol.validation_attempts

        def drive(rt: Any, world: Any) -> None:
            world.add_people(1, start=rt.now)  # the camera that films for the observers
            self._run_until(rt, f"{n} attempts", _rounds_reached(n))

        attempts: list[Attempt] = self._session("validate", room, drive)
        return attempts


def _seed_samplers(rt: Any, seed: int) -> None:
    """Seed the samplers' own random generators, so a seed replays the whole experiment.

    Samplers seed themselves once per runtime (time of drive from ``[runtime] seed``), and
    every session of the experiment opens a runtime with the same config: without this, each
    room's drives would repeat the same random directions. So each session reseeds any
    sampler's ``_rng`` that is a ``random.Random`` from the session's own seed.
    """
    for attribute in rt.services.attributes:
        rng = getattr(attribute.sampler, "_rng", None)
        if isinstance(rng, random.Random):
            rng.seed(seed)


def _rounds_reached(target: int) -> Callable[[Any], bool]:
    """``until`` for Runtime.run: the session's tree has finished ``target`` rounds.

    Read from the blackboard's round counter (what ``Runtime.counts.rounds`` reports) without
    building the whole :class:`~app.runtime.Counts` on every tick.
    """
    from behaviors.common import ROUNDS  # the tree's layer: imported when a session runs

    get = py_trees.blackboard.Blackboard.get

    def until(rt: Any) -> bool:
        return int(get(ROUNDS) or 0) >= target

    return until


def run_protocol(
    seed: int,
    strategy: str = "paper",
    *,
    state_dir: str | Path,
    protocol: Protocol | None = None,
    base_config: Config | None = None,
    progress: Callable[[str], None] | None = None,
) -> ProtocolRun:
    """Run the whole protocol with ``seed`` and ``strategy``, the store in ``state_dir``.

    ``state_dir`` must be new or empty: the protocol starts from a fresh map. ``progress``
    gets one line per finished session. Raises :class:`ProtocolError` if a phase cannot be
    completed and ValueError for bad arguments.
    """
    (run,) = run_protocols(
        seed,
        (strategy,),
        state_dirs=(state_dir,),
        protocol=protocol,
        base_config=base_config,
        progress=progress,
    )
    return run


def run_protocols(
    seed: int,
    strategies: Sequence[str],
    *,
    state_dirs: Sequence[str | Path],
    protocol: Protocol | None = None,
    base_config: Config | None = None,
    progress: Callable[[str], None] | None = None,
    finished: Callable[[ProtocolRun], None] | None = None,
) -> list[ProtocolRun]:
    """:func:`run_protocol` for each of ``strategies`` with one ``seed``, each into its own
    state directory, running phase one once.

    Phase one (exploring both rooms) builds the map from time-of-drive samples and makes no
    choice a strategy could influence: with one seed it is the same, to the byte, for every
    strategy (``tests/test_experiment_protocol.py`` checks the runs against separate ones).
    So it runs once, into the first state directory, and the store is copied into the others
    before phase two; each run's ``wall_s`` counts the shared phase. The copies' explore runs
    keep the first strategy's config in their run records (nothing reads it back). A repeat
    of two strategies saves about 7% of its time this way. ``finished(run)`` is called as
    each run completes, so a caller can keep it before a later strategy's run fails.
    """
    protocol = protocol if protocol is not None else Protocol()
    if not strategies or len(strategies) != len(state_dirs):
        raise ValueError("need one state directory per strategy, and at least one strategy")
    if len(set(strategies)) != len(strategies):
        raise ValueError(f"a strategy is named twice: {', '.join(strategies)}")
    states = [Path(d) for d in state_dirs]
    for state in states:
        if state.exists() and any(state.iterdir()):
            raise ValueError(f"{state} is not empty: the protocol starts from a fresh store")
    configs = [experiment_config(seed, strategy, base_config) for strategy in strategies]
    t0 = time.perf_counter()
    first = _Runner(configs[0], protocol, states[0], seed, progress)
    for room in (protocol.large_room, protocol.small_room):
        first.explore(room)
    shared_s = time.perf_counter() - t0
    runners = [first]
    for config, state in zip(configs[1:], states[1:], strict=True):
        runners.append(first.continued(config, state))
    runs = []
    for strategy, config, runner in zip(strategies, configs, runners, strict=True):
        t1 = time.perf_counter()
        run = _phase_two(runner, seed, strategy, config, protocol, shared_s, t1)
        runs.append(run)
        if finished is not None:
            finished(run)
    return runs


def _phase_two(
    runner: _Runner,
    seed: int,
    strategy: str,
    config: Config,
    protocol: Protocol,
    shared_s: float,
    t0: float,
) -> ProtocolRun:
    """Training phase two and the validation, after ``runner``'s phase one."""
    for room in (protocol.large_room, protocol.small_room):
        runner.train(room)
    attempts = runner.validate(protocol.validation_room)
    picked = pick_of_attempts([a.pick for a in attempts])
    if picked is None:
        raise ProtocolError(
            f"validation in {protocol.validation_room}: no attempt found a node with votes "
            f"(seed {seed})"
        )
    model = PreferenceModel()
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(9)[8])
    area = room_from_label(protocol.validation_room).area
    observers = simulate_observers(model, area, picked, protocol.observers, rng)
    validation = Validation(
        protocol.validation_room,
        tuple(attempts),
        picked,
        observers,
        samples_per_attempt=config.tree.validate_samples,
    )
    return ProtocolRun(
        seed=seed,
        strategy=strategy,
        protocol=protocol,
        state_dir=runner.state_dir,
        sessions=tuple(runner.sessions),
        participants=tuple(runner.participants),
        validation=validation,
        model=model,
        wall_s=shared_s + time.perf_counter() - t0,
        learning=config.learning,
    )


__all__ = [
    "ALPHA",
    "PAPER_ATTRIBUTE",
    "Attempt",
    "Observer",
    "Participant",
    "Protocol",
    "ProtocolError",
    "ProtocolRun",
    "Session",
    "Validation",
    "experiment_config",
    "pick_of_attempts",
    "run_protocol",
    "run_protocols",
    "simulate_observers",
]
