"""``affecta faults``: run the fault campaign on the simulated robot and print its table.

Every fault the robot must survive (serial, plugins, devices, signals, SIGKILL, a damaged
store, a full disk) is injected into the real app on the simulated Create 2, and judged on
three things: the wheels stop within the fault's bound (simulated time, from the simulator's
own logs), the app carries on or exits cleanly with a clear message, and no acknowledged vote
or measurement is lost or duplicated. ``docs/reliability.md`` says what each fault is and how
it is measured. Exit status 1 when anything failed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from app.cli import UserError, seed_value


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("faults", help="run the fault campaign on the simulated robot")
    p.add_argument("--report", metavar="FILE", help="also write the markdown table to FILE")
    p.add_argument(
        "--size",
        choices=("small", "large"),
        default="small",
        help="small fits CI (about a minute on 2 cores); large runs more of everything",
    )
    p.add_argument(
        "--seed", type=seed_value, default=1, help="seed of the whole campaign (default 1)"
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="worker processes (default: 2, or 1 on a single core)",
    )
    p.set_defaults(handler=_faults)


def _faults(args: argparse.Namespace) -> int:
    from app.faults.campaign import format_table, notes, problems, run_campaign

    if args.jobs < 1 or args.jobs > 64:
        raise UserError(f"--jobs must be 1..64, got {args.jobs}")
    report = Path(args.report) if args.report else None
    if report is not None and report.parent and not report.parent.is_dir():
        raise UserError(f"--report: no directory {report.parent}")
    start = time.perf_counter()

    def progress(line: str) -> None:
        print(f"  {line}", file=sys.stderr)

    print(
        f"fault campaign, size {args.size}, seed {args.seed}, {args.jobs} job(s)", file=sys.stderr
    )
    rows = run_campaign(args.size, seed=args.seed, jobs=args.jobs, progress=progress)
    wall = time.perf_counter() - start
    table = format_table(rows)
    found = problems(rows)
    header = (
        f"Fault campaign, size {args.size}, seed {args.seed}: {sum(r.runs for r in rows)} runs "
        f"in {wall:.0f} s; {'all passed' if not found else f'{len(found)} problem(s)'}.\n\n"
    )
    noted = "".join(f"- {line}\n" for line in notes(rows))
    failed = "".join(f"- FAILED: {line}\n" for line in found)
    body = header + table + (f"\n{noted}" if noted else "") + (f"\n{failed}" if failed else "")
    print(body, end="")
    if report is not None:
        try:
            report.write_text(body, encoding="utf-8")
        except OSError as exc:
            raise UserError(f"--report {report}: {exc.strerror or exc}") from None
    return 1 if found else 0
