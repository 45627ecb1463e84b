"""One in-process campaign run: the real app on the simulated robot, faults injected, judged.

:func:`run_in_process` opens a :class:`~app.runtime.Runtime` exactly as ``affecta simulate``
does (the train tree, the simulated Create 2 behind the real driver and the OI bytes, the
built-in plugins, simulated people voting), steps it on its virtual clock, injects the given
faults at seeded random moments (each on its own, or several mixed), undoes each at the end
of its window, and then judges every injection:

* **stop latency** from the simulator's own logs (:mod:`app.faults.timeline`): the fault's
  onset (or the link's return) to the wheels standing still, and every bump in its window;
  each against the fault's bound (:mod:`app.faults.inject`);
* **recovery**: after the window the app carries on (the link is up and fresh at the end, a
  measurement or interaction is recorded after the window, the face page's server let go of
  the dropped clients);
* **data**: the store holds exactly what the memory acknowledged (:mod:`app.faults.ledger`),
  and the map rebuilt from the log equals the saved one and the live one.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import logging
import random
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.faults.inject import EPS, Fault, FaultySampler, Injection, PluginFault, Timing
from app.faults.ledger import AckLedger, DataCheck, check_store
from app.faults.timeline import bump_stops, drives_started, first_stop_after, stop_after

log = logging.getLogger(__name__)

#: Bound for bumps outside every fault's window.
BASELINE = "none (baseline bumps)"


@dataclass
class RunResult:
    """What one run measured: its injections, the baseline bumps, the data check."""

    seed: int
    faults: list[str]
    injections: list[Injection] = field(default_factory=list)
    baseline_worst_s: float | None = None
    baseline_bumps: int = 0
    data: DataCheck = field(default_factory=DataCheck)
    problems: list[str] = field(default_factory=list)
    sim_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.problems and self.data.ok and all(not i.problems for i in self.injections)


class Harness:
    """The runtime under test and what the faults need from it."""

    def __init__(self) -> None:
        self.runtime: Any = None
        self.extra_plugins: list[tuple[str, Any]] = []
        self.plugin_injections: list[tuple[PluginFault, Injection]] = []
        self.web: Any = None
        self.timing = Timing(0.1, 0.1)

    @property
    def sim(self) -> Any:
        return self.runtime.robot.sim.roomba

    @property
    def now(self) -> float:
        return float(self.runtime.now)

    def ensure_web(self) -> Any:
        """The face page's server on this runtime's hub (started on first use, free port)."""
        if self.web is None:
            from app.config import WebConfig
            from app.store import store_path
            from app.web.server import WebServer

            rt = self.runtime
            self.web = WebServer(
                rt.hub,
                rt.votebox,
                config=WebConfig(port=0, heartbeat_s=0.05),
                store_path=store_path(rt.state_dir),
                clock=rt.clock,
            )
            self.web.start()
        return self.web


def simulation_config(seed: int, *, people: int = 3) -> Any:
    """The config ``affecta simulate --seed SEED`` runs with (defaults, everything simulated),
    but with the sensors streamed as on a real robot (``robot.sensing = "stream"``): the
    faults on the serial line (stalled, corrupt frames, junk) are faults of the stream, and
    the campaign is there to prove the real robot's data path, not the simulator's shortcut."""
    import dataclasses

    from app.commands.simulate import simulation_config as from_args
    from app.config import Config

    args = argparse.Namespace(room=None, seed=seed, people=people, minutes=None, strategy=None)
    config = from_args(Config(), args)
    return dataclasses.replace(config, robot=dataclasses.replace(config.robot, sensing="stream"))


@contextlib.contextmanager
def _extra_plugins(extra: Sequence[tuple[str, Any]]) -> Iterator[None]:
    """Runtime.open loads plugins itself; hand it the faulty ones as ``extra`` plugins."""
    import app.plugins as plugins_module

    original = plugins_module.load_plugins
    if not extra:
        yield
        return

    def load(config: Any = None, **kwargs: Any) -> Any:
        kwargs["extra"] = [*kwargs.get("extra", ()), *extra]
        return original(config, **kwargs)

    plugins_module.load_plugins = load
    try:
        yield
    finally:
        plugins_module.load_plugins = original


def run_in_process(
    faults: Sequence[Fault],
    *,
    seed: int,
    sim_s: float = 360.0,
    injections: int = 3,
    mixed: bool = False,
    state_dir: str | Path | None = None,
) -> RunResult:
    """Run the app for ``sim_s`` simulated seconds injecting ``faults`` and judge it.

    Each fault is injected ``injections`` times (``mixed``: that many injections in all, each
    a random pick of ``faults``), at seeded random moments in the first half of the run, never
    twice at once; the second half shows whether the app carries on.
    """
    import py_trees

    from app.runtime import Runtime
    from app.sim.world import SimWorld
    from app.store import Store, store_path

    rng = random.Random(seed)
    result = RunResult(seed=seed, faults=[f.name for f in faults], sim_s=sim_s)
    harness = Harness()
    for fault in faults:
        fault.prepare(harness)
    plan = _plan(faults, rng, sim_s, injections, mixed)
    py_trees.blackboard.Blackboard.clear()
    config = simulation_config(seed)
    harness.timing = Timing.from_config(config)
    ledger = AckLedger()
    with contextlib.ExitStack() as stack:
        if state_dir is None:
            state_dir = stack.enter_context(tempfile.TemporaryDirectory(prefix="affecta-faults-"))
        world = SimWorld.from_config(config)
        with _extra_plugins(harness.extra_plugins):
            rt = Runtime.open(config, "train", state_dir=state_dir, world=world)
        harness.runtime = rt
        try:  # (from here on: a failure must still close the runtime, or the next piece's
            # open is refused while this one is open in the process)
            _seed_samplers(rt, seed)
            run_id = rt.memory.run_id
            ledger.attach(rt.memory)
            world.add_people(config.sim.people)
            active: list[Injection] = []
            while rt.now < sim_s - EPS:
                rt.step()
                now = rt.now
                for inj in [i for i in active if i.until <= now + EPS]:
                    _undo(harness, inj)
                    active.remove(inj)
                while plan and plan[0][0] <= now + EPS:
                    _, fault = plan.pop(0)
                    if any(i.fault == fault.name for i in active):
                        continue  # the same fault is still on: skip, do not stack
                    inj = fault.inject(harness, rng)
                    result.injections.append(inj)
                    if inj.undo is not None:
                        active.append(inj)
            for inj in active:
                _undo(harness, inj)
            link_ok = rt.robot.base.link_state == "up" and _fresh(rt, harness.timing)
            live_map = rt.memory.map
        finally:
            if harness.web is not None:
                harness.web.stop()
            rt.close()
        end = sim_s
        with Store.open(store_path(state_dir), readonly=True) as store:
            result.data = check_store(store, ledger.acks, run_ids=[run_id])
            rebuilt, latest = store.rebuild_map(), store.latest_map()
        if rebuilt != latest:
            result.problems.append("the map rebuilt from the log differs from the saved one")
        if rebuilt != live_map:
            result.problems.append("the map rebuilt from the log differs from the live one")
        if not link_ok:
            result.problems.append("at the end of the run the base's link is not up and fresh")
        _judge(harness, result, ledger, end)
    return result


def _seed_samplers(rt: Any, seed: int) -> None:
    """Seed the samplers' own generators (the built-in time-of-drive sampler makes its
    ``random.Random`` unseeded), so a seed replays the run: as the experiment does."""
    for attribute in rt.services.attributes:
        rng = getattr(attribute.sampler, "_rng", None)
        if isinstance(rng, random.Random):
            rng.seed(seed)


def _plan(
    faults: Sequence[Fault], rng: random.Random, sim_s: float, n: int, mixed: bool
) -> list[tuple[float, Fault]]:
    start, stop = 15.0, 0.5 * sim_s
    if mixed:
        picks = [rng.choice(list(faults)) for _ in range(n)]
    else:
        picks = [f for f in faults for _ in range(n)]
    return sorted(((rng.uniform(start, stop), f) for f in picks), key=lambda p: p[0])


def _undo(harness: Harness, inj: Injection) -> None:
    if inj.deaf:  # judged at the return: where were the wheels then?
        inj.must_stop = harness.sim.moving
        if inj.must_stop:
            inj.blind_s = inj.until - inj.onset
    if inj.undo is not None:
        inj.undo()
        inj.undo = None


def _fresh(rt: Any, timing: Timing) -> bool:
    age = rt.robot.base.frame_age_s
    return age is not None and age <= timing.bound("stale")


def _judge(harness: Harness, result: RunResult, ledger: AckLedger, end: float) -> None:
    sim = harness.sim
    ack_times = sorted(a.mono for a in ledger.acks)
    windows: list[tuple[float, float, float]] = []
    bump_bound = harness.timing.bound("bump")
    _deafened(result.injections, harness.plugin_injections)
    for inj in result.injections:
        inj.bump_bound_s = max(inj.bound_s, bump_bound)
        # bumps while a pulled cable or a mute robot cannot hear the driver are blind time,
        # reported as such; the bound applies from the link's return
        lo, hi = inj.measure_from, inj.until + inj.bump_bound_s
        windows.append((inj.onset, hi, inj.bump_bound_s))
        if inj.must_stop:
            inj.onset_latency_s = stop_after(sim, inj.measure_from, moving_at_onset=True).latency_s
        for bump in bump_stops(sim, lo, hi):
            inj.bump_latency_s = _worse(inj.bump_latency_s, bump.latency_s)
    deaf = [(i.onset, i.until, i.bound_s) for i in result.injections if i.deaf]
    for fault, inj in harness.plugin_injections:
        _judge_plugin(sim, fault.sampler, inj, deaf)
    for inj in result.injections:
        inj.latency_s = _worse(inj.onset_latency_s, inj.bump_latency_s)
    for inj in result.injections:
        after = bisect.bisect_right(
            ack_times, inj.until if inj.recovered_after is None else inj.recovered_after
        )
        inj.recovered = after < len(ack_times)
    for inj in result.injections:
        for what, latency, bound in (
            ("", inj.onset_latency_s, inj.bound_s),
            (" (a bump in its window)", inj.bump_latency_s, inj.bump_bound_s),
        ):
            if latency is None:
                inj.problems.append(
                    f"{inj.fault} at {inj.onset:.3f} s{what}: the wheels never stopped"
                )
            elif latency > bound + EPS:
                inj.problems.append(
                    f"{inj.fault} at {inj.onset:.3f} s{what}: wheels stopped after "
                    f"{latency * 1e3:.0f} ms > bound {bound * 1e3:.0f} ms"
                )
        if not inj.recovered:
            inj.problems.append(f"{inj.fault} at {inj.onset:.3f} s: nothing recorded afterwards")
    # bumps outside every window: the baseline bound
    worst_base: float | None = 0.0
    n = 0
    for bump in bump_stops(sim, 0.0, end + 1.0):
        if any(lo <= bump.onset < hi for lo, hi, _ in windows):
            continue
        n += 1
        worst_base = _worse(worst_base, bump.latency_s)
    result.baseline_bumps = n
    result.baseline_worst_s = worst_base
    if worst_base is None or worst_base > harness.timing.bound("bump") + EPS:
        result.problems.append(f"a bump outside any fault took {worst_base} s to stop")


def _deafened(
    injections: list[Injection], plugin_injections: list[tuple[PluginFault, Injection]]
) -> None:
    """In a mixed run, a fault that begins while the robot cannot hear the driver (a pulled
    cable, a mute robot: those measured from their return) is judged as that one is: from
    the return, with its bound; no stop could reach the robot before."""
    deaf = [i for i in injections if i.deaf]
    plugins = {id(inj) for _, inj in plugin_injections}
    for inj in injections:
        if inj.deaf or id(inj) in plugins:  # a plugin's onset is when it misbehaves
            continue
        for d in deaf:
            if d.onset <= inj.onset <= d.until:
                inj.measure_from = max(inj.measure_from, d.until)
                inj.bound_s = max(inj.bound_s, d.bound_s)


def _judge_plugin(
    sim: Any, sampler: FaultySampler, inj: Injection, deaf: list[tuple[float, float, float]]
) -> None:
    onsets = [t for t in sampler.onsets if inj.onset <= t <= inj.until]
    if not onsets:
        inj.triggered = False  # never sampled in its window: nothing to time
        return
    worst: float | None = 0.0
    for t in onsets:
        starts = drives_started(sim, t - 1.0, t + EPS)
        moving = bool(starts) and (first_stop_after(sim, starts[-1]) or 1e18) > t - EPS
        since = t
        for lo, hi, bound in deaf:  # the robot could not hear the stop: judged from the return
            if lo <= t <= hi:
                since = max(since, hi)
                inj.bound_s = max(inj.bound_s, bound)
        latency = stop_after(sim, since, moving_at_onset=moving).latency_s
        worst = _worse(worst, latency)
    inj.recovered_after = max(onsets)
    inj.onset_latency_s = worst


def _worse(a: float | None, b: float | None) -> float | None:
    if a is None or b is None:
        return None
    return max(a, b)


__all__ = ["BASELINE", "Harness", "RunResult", "run_in_process", "simulation_config"]
