"""``affecta bench``: benchmarks that print figures (ratios against a reference run)."""

from __future__ import annotations

import argparse

from app.modes import MODES


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("bench", help="run a benchmark and print its figures")
    which = parser.add_subparsers(dest="bench", metavar="BENCH", required=True)
    m = which.add_parser(
        "map", help="µs per sample of the context map, against MiniSom on the same data"
    )
    m.add_argument("--rounds", type=int, default=5, help="interleaved rounds (median shown)")
    m.add_argument("--quick", action="store_true", help="fewer samples (a smoke run)")
    m.set_defaults(handler=_map)
    t = which.add_parser(
        "tree", help="CPU per tick of the robot loop vs a bare py_trees tree; simulated speed"
    )
    t.add_argument("--mode", choices=MODES, default="train")
    t.add_argument("--seconds", type=float, default=1800.0, help="simulated seconds to run")
    t.add_argument(
        "--sensing",
        choices=("auto", "query", "stream"),
        default="auto",
        help="how the driver reads the simulated robot (auto: query; stream: a real robot's path)",
    )
    t.add_argument("--quick", action="store_true", help="60 simulated seconds (a smoke run)")
    t.set_defaults(handler=_tree)


def _tree(args: argparse.Namespace) -> int:
    from app import bench_tree

    seconds = 60.0 if args.quick else args.seconds
    result = bench_tree.bench_tree(mode=args.mode, seconds=seconds, sensing=args.sensing)
    print(bench_tree.report(result))
    return 0


def _map(args: argparse.Namespace) -> int:
    from app import benchmark

    rounds = max(1, args.rounds)
    small_n, big_n = (200, 10) if args.quick else (2000, 60)
    print("context map: µs per sample, ours = locate + update + record_vote,")
    print("MiniSom = winner + update with the same rule (median of interleaved rounds)")
    print(f"{'size':<28}{'ours µs':>10}{'MiniSom µs':>12}{'speed-up':>10}")
    for rows, n_attr, n in ((10, 3, small_n), (100, 64, big_n)):
        t = benchmark.bench_map_size(rows, rows, n_attr, samples=n, rounds=rounds)
        theirs = "n/a" if t.minisom_us is None else f"{t.minisom_us:.1f}"
        ratio = "n/a (pip install minisom)" if t.ratio is None else f"{t.ratio:.2f}x"
        print(f"{t.label:<28}{t.ours_us:>10.1f}{theirs:>12}{ratio:>10}")
    print()
    print("what a neighbourhood radius buys at 100x100, 64 attributes")
    print(f"{'radius':<10}{'ours µs':>10}{'vs exact':>10}{'mean |drift| from exact':>26}")
    results = benchmark.bench_radius(
        100, 100, 64, [None, 8, 4, 2, 1], samples=big_n, rounds=max(1, rounds // 2)
    )
    exact_us = results[0].ours_us
    for r in results:
        label = "none" if r.radius is None else f"{r.radius:g}"
        print(
            f"{label:<10}{r.ours_us:>10.1f}{exact_us / r.ours_us:>9.1f}x{r.mean_abs_drift:>26.2e}"
        )
    return 0
