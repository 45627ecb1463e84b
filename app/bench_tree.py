"""Benchmark of the robot loop: the app's tree on the simulated robot against bare py_trees
trees of the same node count, ticked in the same run, and simulated seconds per CPU second.

Every figure is CPU time per tick (``time.process_time``, read once per block of ticks, so
load from other processes does not count and the reading costs nothing per tick; it does
count the OpenCV threads of a face search, which are the app's work):

* **whole loop**: one iteration of :meth:`Runtime.step` (tick, clock, robot poll, world);
* **simulated hardware**: the part of that spent inside the simulated devices (the Create 2's
  physics and its answers, the camera's rendering, the microphone's noise), timed around
  their entry points; a real robot spends none of it;
* **app loop**: the whole loop less the simulated hardware: what the app costs per tick;
* **app tree tick**: the tree's own tick (behaviours and the driver calls they make, less
  the simulated hardware those calls ran);
* two bare trees of py_trees' dummy behaviours with the app tree's node count, ticked in
  blocks interleaved with the app's so both see the same machine: one **shaped like the
  app's** (a guard that fails, a memory sequence whose first leaf runs: about four nodes
  ticked), and one whose **every node is ticked** every tick (sequences of succeeding
  leaves, the last one running);
* the **machine's pace**: a plain 8-node tree (a sequence of six succeeding leaves and a
  running one), which the project's design notes (outside this repository) measured at
  about 50 µs a tick on the development VM
  (:data:`REFERENCE_PLAIN_8_US`), ticked in the same blocks. This VM's speed swings by a
  factor of up to two within the hour (other tenants), which moves every absolute figure but
  hardly the ratios; the speed scaled to the reference machine's pace says what the same
  run would give there.
"""

from __future__ import annotations

import dataclasses
import functools
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import py_trees

from app.config import Config
from app.runtime import Runtime
from app.sim.world import SimWorld

#: CPU µs per tick of a plain 8-node py_trees tree on the development VM, as the project's
#: design notes measured it: the reference pace every speed is scaled to.
REFERENCE_PLAIN_8_US = 50.0


@dataclass(frozen=True)
class TreeBench:
    mode: str
    sensing: str
    nodes: int
    ticks: int
    tree_us: float
    loop_us: float
    hardware_us: float
    bare_shape_us: float
    bare_full_us: float
    #: The plain 8-node tree (the machine's pace; see :data:`REFERENCE_PLAIN_8_US`).
    plain_8_us: float
    simulated_s: float
    cpu_s: float
    wall_s: float

    @property
    def app_loop_us(self) -> float:
        return self.loop_us - self.hardware_us

    @property
    def speed(self) -> float:
        """Simulated seconds per wall-clock second of the loop (the bare trees, interleaved
        for the comparison, are not counted)."""
        return self.simulated_s / self.wall_s

    @property
    def cpu_speed(self) -> float:
        """Simulated seconds per second of the loop's CPU time (all its threads)."""
        return self.simulated_s / self.cpu_s

    @property
    def reference_speed(self) -> float:
        """:attr:`cpu_speed` at the reference machine's pace (this machine's plain 8-node
        tick against :data:`REFERENCE_PLAIN_8_US`)."""
        return self.cpu_speed * self.plain_8_us / REFERENCE_PLAIN_8_US


def plain_tree(nodes: int = 8) -> py_trees.behaviour.Behaviour:
    """A sequence of ``nodes - 2`` succeeding leaves and a running one: every node ticks."""
    if nodes < 2:
        raise ValueError(f"a plain tree needs at least 2 nodes, got {nodes}")
    leaves: list[py_trees.behaviour.Behaviour] = [
        py_trees.behaviours.Success(f"plain {i}") for i in range(nodes - 2)
    ]
    leaves.append(py_trees.behaviours.Running("plain running"))
    return py_trees.composites.Sequence("plain", memory=False, children=leaves)


def bare_tree_like(root: py_trees.behaviour.Behaviour) -> py_trees.behaviour.Behaviour:
    """Dummy behaviours with the same shape (composites and leaves) as ``root``: the guard
    fails and the task's first leaf runs, as in the app tree most of the time."""

    def copy(node: py_trees.behaviour.Behaviour, first: bool) -> py_trees.behaviour.Behaviour:
        if isinstance(node, py_trees.composites.Selector):
            kids = [copy(c, i == 0) for i, c in enumerate(node.children)]
            return py_trees.composites.Selector(
                f"bare {node.name}", memory=node.memory, children=kids
            )
        if isinstance(node, py_trees.composites.Sequence):
            kids = [copy(c, False) for c in node.children]
            return py_trees.composites.Sequence(
                f"bare {node.name}", memory=node.memory, children=kids
            )
        if first:  # the guard: clear, so the task runs
            return py_trees.behaviours.Failure(f"bare {node.name}")
        return py_trees.behaviours.Running(f"bare {node.name}")

    return copy(root, False)


def bare_tree_full(root: py_trees.behaviour.Behaviour) -> py_trees.behaviour.Behaviour:
    """Dummy behaviours, as many composites and leaves as ``root``, every one ticked on every
    tick: non-memory sequences of succeeding leaves, the very last leaf running."""
    leaves = [n for n in root.iterate() if not n.children]
    last = leaves[-1]

    def copy(node: py_trees.behaviour.Behaviour) -> py_trees.behaviour.Behaviour:
        if node.children:
            return py_trees.composites.Sequence(
                f"bare {node.name}", memory=False, children=[copy(c) for c in node.children]
            )
        if node is last:
            return py_trees.behaviours.Running(f"bare {node.name}")
        return py_trees.behaviours.Success(f"bare {node.name}")

    return copy(root)


class _Stopwatch:
    """Time spent inside wrapped callables (the simulated devices' entry points), in all and
    while the tree ticks (a drive command or a camera frame the behaviours asked for)."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self.in_tick_seconds = 0.0
        self.ticking = False

    def wrap(self, owner: Any, name: str) -> None:
        original: Callable[..., Any] = getattr(owner, name)

        @functools.wraps(original)
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                spent = time.perf_counter() - t0
                self.seconds += spent
                if self.ticking:
                    self.in_tick_seconds += spent

        setattr(owner, name, timed)

    def mark_ticks(self, root: py_trees.behaviour.Behaviour) -> None:
        """Note when ``root`` is ticking (the runtime calls its ``tick_once``)."""
        original = root.tick_once

        def tick_once() -> None:
            self.ticking = True
            try:
                original()
            finally:
                self.ticking = False

        root.tick_once = tick_once  # type: ignore[method-assign]


def _time_simulated_hardware(rt: Runtime) -> _Stopwatch:
    watch = _Stopwatch()
    robot = rt.robot
    sim = robot.sim
    if sim is not None:
        for name in ("receive", "read", "in_waiting", "discard_output"):
            watch.wrap(sim.roomba, name)
    for device, names in ((robot.camera, ("read",)), (robot.microphone, ("noise",))):
        if type(device).__name__.startswith("Sim"):
            for name in names:
                watch.wrap(device, name)
    return watch


def bench_tree(
    config: Config | None = None,
    *,
    mode: str = "train",
    seconds: float = 1800.0,
    seed: int = 1,
    sensing: str = "auto",
) -> TreeBench:
    """Run ``mode`` for ``seconds`` simulated seconds with people present; the figures."""
    from app.testing import sim_config

    cfg = config if config is not None else sim_config(seed, runtime={"seed": seed})
    cfg = dataclasses.replace(
        cfg,
        runtime=dataclasses.replace(cfg.runtime, seed=seed),
        robot=dataclasses.replace(cfg.robot, sensing=sensing),
    )
    with tempfile.TemporaryDirectory() as state:
        world = SimWorld(cfg.robot.sim.room, gap_s=5.0, seed=seed)
        rt = Runtime.open(cfg, mode, state_dir=state, world=world)
        try:
            world.add_people(3, start=0.0)
            watch = _time_simulated_hardware(rt)
            watch.mark_ticks(rt.root)
            bare_shape, bare_full = bare_tree_like(rt.root), bare_tree_full(rt.root)
            plain = plain_tree(8)
            nodes = sum(1 for _ in rt.root.iterate())
            assert nodes == sum(1 for _ in bare_full.iterate())
            app_cpu = shape_cpu = full_cpu = plain_cpu = 0.0
            tree_wall = hardware_wall = loop_wall = 0.0
            bare_ticks = ticks = 0
            start = rt.now
            end = start + seconds
            block = 200
            while rt.now < end:
                t0 = time.process_time()
                w0, h0, s0 = time.perf_counter(), watch.seconds, rt.stats.total_s
                k0 = watch.in_tick_seconds
                n = 0
                while n < block and rt.now < end:
                    rt.step()
                    n += 1
                w1 = time.perf_counter()
                t1 = time.process_time()
                for _ in range(block):
                    bare_shape.tick_once()
                t2 = time.process_time()
                for _ in range(block):
                    bare_full.tick_once()
                t3 = time.process_time()
                for _ in range(block):
                    plain.tick_once()
                t4 = time.process_time()
                app_cpu += t1 - t0
                shape_cpu += t2 - t1
                full_cpu += t3 - t2
                plain_cpu += t4 - t3
                loop_wall += w1 - w0
                hardware_wall += watch.seconds - h0
                tree_wall += (rt.stats.total_s - s0) - (watch.in_tick_seconds - k0)
                bare_ticks += block
                ticks += n
            # wall-clock shares of the loop, applied to its CPU time
            cpu_per_wall = app_cpu / loop_wall
            loop_us = app_cpu / ticks * 1e6
            hardware_us = hardware_wall * cpu_per_wall / ticks * 1e6
            tree_us = tree_wall * cpu_per_wall / ticks * 1e6
            return TreeBench(
                mode=mode,
                sensing=rt.robot.base.sensing,
                nodes=nodes,
                ticks=ticks,
                tree_us=tree_us,
                loop_us=loop_us,
                hardware_us=hardware_us,
                bare_shape_us=shape_cpu / bare_ticks * 1e6,
                bare_full_us=full_cpu / bare_ticks * 1e6,
                plain_8_us=plain_cpu / bare_ticks * 1e6,
                simulated_s=rt.now - start,
                cpu_s=app_cpu,
                wall_s=loop_wall,
            )
        finally:
            rt.close()


def report(b: TreeBench) -> str:
    def ratio(us: float) -> str:
        full, shaped = us / b.bare_full_us, us / b.bare_shape_us
        return f"{full:4.1f}x every-node bare, {shaped:4.1f}x shaped bare"

    return "\n".join(
        [
            f"{b.mode} tree, {b.nodes} nodes, {b.ticks} ticks ({b.simulated_s:.0f} simulated s), "
            f"sensing = {b.sensing}",
            f"  bare py_trees tree, every node ticked:   {b.bare_full_us:7.1f} µs CPU per tick",
            f"  bare py_trees tree, shaped like the app: {b.bare_shape_us:7.1f} µs",
            f"  app tree tick (less simulated hardware): {b.tree_us:7.1f} µs  ({ratio(b.tree_us)})",
            f"  app loop (whole loop less sim hardware): {b.app_loop_us:7.1f} µs  "
            f"({ratio(b.app_loop_us)}; target <= 2x)",
            f"  simulated hardware (robot, camera, mic): {b.hardware_us:7.1f} µs",
            f"  whole loop (tick, robot, world):         {b.loop_us:7.1f} µs  ({ratio(b.loop_us)})",
            f"  speed: {b.speed:.0f} simulated seconds per wall-clock second (target >= 1000x); "
            f"{b.cpu_speed:.0f} per CPU second",
            f"  machine's pace: a plain 8-node tree ticks in {b.plain_8_us:.1f} µs here "
            f"(the reference pace: {REFERENCE_PLAIN_8_US:.0f} µs); at that pace the speed would be "
            f"{b.reference_speed:.0f}x",
        ]
    )
