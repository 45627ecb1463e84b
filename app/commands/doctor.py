"""``affecta doctor``: check this machine for running the robot; say what is wrong and the fix.

One line per check (serial port, robot and its OI mode, camera, microphone, voice, state
directory, plugins) with ✓ or ✗, what was found and the fix; exit status 0 when every check
passed, 1 when one failed. ``--json`` prints the checks as a JSON array instead. The checks are
in :mod:`app.doctor`.
"""

from __future__ import annotations

import argparse
import json

from app.cli import add_config_option, add_state_option
from app.commands._common import config_from_args
from app.config import ConfigError


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "doctor",
        help="check this machine for running the robot (devices, permissions, store, plugins)",
        description="Check the serial port, the robot and its OI mode, the camera, the "
        "microphone, espeak-ng, the state directory and the plugins; print the fix for each "
        "problem. Exit status 0 when all pass, 1 otherwise.",
    )
    add_config_option(parser)
    add_state_option(parser)
    parser.add_argument("--json", action="store_true", help="print the checks as JSON")
    parser.add_argument(
        "--wait",
        type=float,
        default=1.0,
        metavar="S",
        help="seconds to wait for the robot's first sensor frame (default 1)",
    )
    parser.add_argument(
        "--speak", action="store_true", help="also play the test sentence on the speaker"
    )
    parser.set_defaults(handler=_doctor)


def _doctor(args: argparse.Namespace) -> int:
    from app.doctor import Check, render, run_checks

    if not args.wait > 0:
        from app.cli import UserError

        raise UserError(f"--wait must be > 0 seconds, got {args.wait}")
    try:
        config = config_from_args(args)
    except ConfigError as exc:
        checks = [
            Check("config", False, str(exc), "fix the config file (see deploy/config.example.toml)")
        ]
    else:
        head = Check("config", True, f"{config.source} (robot.backend = {config.robot.backend!r})")
        checks = [head, *run_checks(config, state=args.state, wait_s=args.wait, speak=args.speak)]
    if args.json:
        print(json.dumps([c.to_json() for c in checks], indent=2, ensure_ascii=False))
    else:
        print(render(checks), end="")
    return 0 if all(c.ok for c in checks) else 1
