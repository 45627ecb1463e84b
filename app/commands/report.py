"""``affecta report --state DIR --out DIR``: the paper's figures and tables from a robot's store.

A lab that ran the robot with real people gets Figures 2-4 (context map, fitness per room,
best behaviour per node), the per-room vote table and ``summary.json`` from its own data. The
rooms are the labels the store recorded (``[robot.sim] room`` in simulation, the ``room``
the robot was run with otherwise). Observers of a validation study are not in the store:
``--validation K/N`` adds the exact one-sided binomial test of K of N preferring the robot.
A node's best behaviour (Figure 4, the validation picks) is named by the learning strategy the
store's interactions recorded (else ``--config``'s), as the robot names the behaviour it
performs there.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from app.cli import UserError, add_config_option, add_state_option, directory_value
from app.commands._common import config_from_args, strategy_for_store
from app.store import Store, StoreError, resolve_state_dir, store_path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help="figures and tables of the paper from a robot's store",
        description="Write context_map.png, fitness.png, behavior_map.png, summary.json and "
        "report.md from the store in --state.",
    )
    add_state_option(p)
    add_config_option(p)
    p.add_argument(
        "--out", type=directory_value, required=True, metavar="DIR", help="directory to write to"
    )
    p.add_argument(
        "--validation",
        metavar="K/N",
        help="a validation study's result: K of N observers preferred the robot's pick",
    )
    p.set_defaults(handler=_report)


def parse_validation(text: str) -> tuple[int, int]:
    """``"58/90"`` -> (58, 90), with 0 <= K <= N and N >= 1."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
    if m is None:
        raise UserError(f"--validation must look like K/N (e.g. 58/90), got {text!r}")
    from app.stats import BINOMIAL_MAX_N

    k, n = int(m.group(1)), int(m.group(2))
    if n < 1 or k > n:
        raise UserError(f"--validation: need 0 <= K <= N and N >= 1, got {k}/{n}")
    if n > BINOMIAL_MAX_N:  # (as affecta stats binomial: the exact test holds N+1 weights)
        raise UserError(f"--validation: N must be at most {BINOMIAL_MAX_N:,}, got {n:,}")
    return k, n


def _report(args: argparse.Namespace) -> int:
    from app.experiment.report import REPORT_FILE, behaviour_names, write_store_report

    votes = parse_validation(args.validation) if args.validation is not None else None
    config = config_from_args(args)
    try:
        state = resolve_state_dir(args.state, config.store.state_dir, create=False)
    except StoreError as exc:
        raise UserError(str(exc)) from None
    if not store_path(state).exists():
        raise UserError(f"{state}: no store here (run the robot or `affecta simulate` first)")
    try:
        # write_store_report would say "no map yet" of a store whose snapshots are gone
        with Store.open(store_path(state), create=False, readonly=True) as store:
            store.check_initial_snapshot()
        summary = write_store_report(
            state,
            args.out,
            validation_votes=votes,
            # the strategy that chose the store's pairs names each node's best, as the robot does
            strategy_for=lambda store: strategy_for_store(store, config),
            labels=behaviour_names(config),  # (the robot's table: what its people saw)
        )
    except (StoreError, ValueError) as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:  # (the disk filled up, a figure's file is a directory, ...)
        raise UserError(f"{args.out}: cannot write the report: {exc}") from None
    for room, r in summary["rooms"].items():
        best = "no votes yet" if r["best_behavior"] is None else f"best {r['best_behavior']}"
        worst = "" if r["worst_behavior"] is None else f", worst {r['worst_behavior']}"
        print(f"room {room}: {best}{worst} ({r['votes']} votes)", file=sys.stdout)
    print(Path(args.out) / REPORT_FILE)
    return 0
