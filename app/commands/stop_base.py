"""``affecta stop-base``: stop the Create 2 after the app died without stopping it.

The work is :mod:`app.emergency_stop`'s; the CLI runs it before it builds its parser, so
the stop goes out without the other commands' imports. This module only lists the command
in ``affecta --help`` (and for anything that walks the parser).
"""

from __future__ import annotations

import argparse

from app.emergency_stop import add_arguments, run


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "stop-base",
        help="stop the robot's wheels and leave Passive mode (the service runs it after a kill)",
        description="Open the Create 2's serial port, stop the wheels, pause the stream and "
        "leave Passive mode, without starting the app. Exit status 0 when the stop was sent "
        "(or the config's robot is the simulated one), 2 when the port cannot be reached.",
    )
    add_arguments(p)
    p.set_defaults(handler=run)
