"""``affecta status``: what a robot has learned (read-only, safe while it runs), and its
transition log replayed (``--transitions``)."""

from __future__ import annotations

import argparse
import json

from app.cli import UserError, add_config_option, add_state_option, count_value
from app.commands._common import config_from_args
from app.store import Store, StoreError, resolve_state_dir, store_path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="show what a robot has learned")
    add_config_option(p)
    add_state_option(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument(
        "--transitions",
        action="store_true",
        help="replay the behaviour tree's status changes (transitions.jsonl)",
    )
    p.add_argument(
        "--last", type=count_value, metavar="N", help="with --transitions: only the last N"
    )
    p.set_defaults(handler=_status)


def _status(args: argparse.Namespace) -> int:
    from app.run_summary import format_summary, summarise

    config = config_from_args(args)
    try:
        state = resolve_state_dir(args.state, config.store.state_dir, create=False)
    except StoreError as exc:
        raise UserError(str(exc)) from None
    if args.transitions:
        return _transitions(state, args)
    path = store_path(state)
    if not path.is_file():
        raise UserError(f"no store in {state} (run affecta simulate --state {state} first)")
    try:
        with Store.open(path, create=False, readonly=True) as store:
            data = summarise(store)
    except StoreError as exc:
        raise UserError(str(exc)) from None
    if args.json:
        print(json.dumps(data, indent=2))
        return 0
    print(f"state: {state}")
    print(format_summary(data, _labels(args)))
    rows = data["vote_counts"]
    if rows:
        from app.run_summary import room_label

        rooms = [room_label(r["room"]) for r in rows]  # (as report.md names them)
        width = max(8, *(len(room) + 1 for room in rooms))
        print(
            f"{'room':<{width}}{'behaviour':>10}{'shown':>7}{'votes':>7}{'wins':>6}{'fitness':>9}"
        )
        for room, r in zip(rooms, rows, strict=True):
            fit = "-" if r["fitness"] is None else f"{r['fitness']:.0%}"
            print(
                f"{room:<{width}}{r['behavior']:>10}{r['shown']:>7}{r['votes']:>7}"
                f"{r['wins']:>6}{fit:>9}"
            )
    return 0


def _transitions(state: object, args: argparse.Namespace) -> int:
    from pathlib import Path

    from app.runtime import TRANSITIONS_FILE, read_transitions

    path = Path(str(state)) / TRANSITIONS_FILE
    if not path.is_file():
        raise UserError(f"no transition log in {state} ({TRANSITIONS_FILE} is written by a run)")
    try:
        # (--last reads only the end of the log, which is never cut: months of a robot)
        items = list(read_transitions(path, last=args.last))
    except ValueError as exc:
        raise UserError(str(exc)) from None
    for t in items:
        if args.json:
            print(t.to_json())
        else:
            run = "" if t.run is None else f"run {t.run:<4} "
            print(f"{run}{t.t:10.3f}s  tick {t.tick:>7}  {t.node:<20} {t.old:>8} -> {t.new}")
    return 0


def _labels(args: argparse.Namespace) -> dict[int, str]:
    """The behaviours' names in the config's table ("2 lively", as ``simulate`` says them);
    none when that table cannot be read (status still shows what was learned)."""
    from app.behavior_table import BehaviorTableError, configured_behavior_table

    try:
        table = configured_behavior_table(config_from_args(args))
    except (BehaviorTableError, UserError):
        return {}
    return table.labels()
