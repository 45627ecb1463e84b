"""``affecta stop-base``: stop the Create 2 after the app died without stopping it.

The app stops the wheels itself on every way out it sees (SIGINT, SIGTERM, an exception, the
end of a run). A SIGKILL, the watchdog's abort or a crash inside C code leaves no chance, and
the Open Interface has no timeout: the robot keeps its last drive command until it hears
another. deploy/affecta.service runs this command as ``ExecStopPost=``, which systemd runs
after the service's process has gone, however it went, before any restart. It sends the
robot a stop (Drive Direct 0, repeated so that a half-written command is finished first),
pauses the sensor stream and leaves Passive mode, so the robot also charges on the dock.
"""

from __future__ import annotations

import argparse
import logging

from app.cli import UserError, add_config_option
from app.commands._common import config_from_args

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "stop-base",
        help="stop the robot's wheels and leave Passive mode (the service runs it after a kill)",
        description="Open the Create 2's serial port, stop the wheels, pause the stream and "
        "leave Passive mode, without starting the app. Exit status 0 when the stop was sent "
        "(or the config's robot is the simulated one), 2 when the port cannot be reached.",
    )
    add_config_option(p)
    p.add_argument(
        "--port",
        metavar="URL",
        help="serial port or pyserial URL (default: [robot] port of the config)",
    )
    p.set_defaults(handler=_stop_base)


def _stop_base(args: argparse.Namespace) -> int:
    from app.hardware.roomba import stop_robot

    config = config_from_args(args)
    robot = config.robot
    if args.port is None and robot.backend != "roomba":
        print("affecta: the config's robot is the simulated one: it stops with its process")
        return 0
    url = args.port if args.port is not None else robot.port
    try:
        written = stop_robot(url, robot.baudrate, brc_wake=robot.brc_wake)
    except (OSError, ValueError) as exc:  # (a bad URL or baud rate is a ValueError)
        raise UserError(
            f"cannot send the stop to the robot on {url}: {exc} (if its cable is out or it is "
            "off, it may still be moving: press its Clean button or lift it)"
        ) from None
    print(f"affecta: stop sent to the robot on {url} ({written} bytes): wheels stopped, Passive")
    return 0
