"""The ``affecta`` command line.

Each sub-command lives in its own module under :mod:`app.commands` and registers itself with
``register(subparsers)``; the modules are found with :mod:`pkgutil`, so adding a command is
adding a file. A command's handler takes the parsed arguments and returns an exit status.

Errors a user can fix (config, bad arguments, a damaged store) are :class:`UserError` (or
:class:`~app.config.ConfigError`): printed to stderr as one line, exit status 2, no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import math
import os
import pkgutil
import sys
from collections.abc import Callable, Sequence
from typing import Any

from app import __version__
from app.config import ConfigError

log = logging.getLogger(__name__)

Handler = Callable[[argparse.Namespace], int]


class UserError(Exception):
    """An error the user can fix; printed as ``affecta: MESSAGE`` with exit status 2."""


def add_config_option(parser: argparse.ArgumentParser) -> None:
    """The ``--config FILE`` option every command takes (else ``$AFFECTA_CONFIG``)."""
    parser.add_argument(
        "--config",
        metavar="FILE",
        default=argparse.SUPPRESS,
        help="TOML config file (default: $AFFECTA_CONFIG, else built-in defaults)",
    )


def directory_value(text: str) -> str:
    """argparse ``type`` of a directory option (``--state``, ``--to``, ``--out``): not empty.

    ``Path("")`` is the current directory, so an empty value (an unset shell variable, say)
    would put a store or a report there, or fall back to another state directory, without
    a word.
    """
    if not text.strip():
        raise argparse.ArgumentTypeError("must not be empty (give a directory)")
    return text


def add_state_option(parser: argparse.ArgumentParser, required: bool = False) -> None:
    """The ``--state DIR`` option (else ``$AFFECTA_STATE_DIR``, else the config's, else the
    user state dir: :func:`app.store.resolve_state_dir`)."""
    parser.add_argument(
        "--state",
        type=directory_value,
        metavar="DIR",
        required=required,
        help="state directory holding the robot's store (default: $AFFECTA_STATE_DIR, else "
        "the config's [store] state_dir, else the platform's user state directory)",
    )


def _integer_at_least_0(message: str) -> Callable[[str], int]:
    """An argparse ``type``: an integer >= 0, refused with ``message``, not ``'-3'``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{message}, not {text!r}") from None
        if value < 0:
            raise argparse.ArgumentTypeError(f"{message}, not {value}")
        return value

    return parse


#: argparse ``type`` of a ``--seed``: an integer >= 0 (what numpy's seeding takes).
seed_value = _integer_at_least_0("a seed is an integer >= 0")
#: argparse ``type`` of a count (``--last N``): an integer >= 0.
count_value = _integer_at_least_0("expected an integer >= 0")


def positive_number(text: str) -> float:
    """argparse ``type`` of a length or rate: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, not {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, not {text}")
    return value


#: Longest participant label: a study's code, not a name or a note.
MAX_LABEL = 64


def participant_label(text: str) -> str:
    """argparse ``type`` of ``--participant``: a study's code for a person ("P03"), 1 to
    :data:`MAX_LABEL` printable characters with no spaces at its ends (kept in the store
    with every vote, and so in every export a lab makes of it)."""
    label = text.strip()
    if not label or len(label) > MAX_LABEL or not label.isprintable():
        raise argparse.ArgumentTypeError(
            f"a participant label is 1 to {MAX_LABEL} printable characters, not {text!r}"
        )
    return label


def room_label_arg(text: str) -> str:
    """argparse ``type`` of ``run --room``: a label for the room, 1 to :data:`MAX_LABEL`
    printable characters with no spaces at its ends, and no ``|`` (report.md's tables): an
    empty one printed as a blank room, and " Lab A" was another room than "Lab A"."""
    from app.run_summary import UNKNOWN_ROOM

    label = text.strip()
    if not label or len(label) > MAX_LABEL or not label.isprintable() or "|" in label:
        raise argparse.ArgumentTypeError(
            f"a room label is 1 to {MAX_LABEL} printable characters without '|', not {text!r}"
        )
    if label == UNKNOWN_ROOM:  # (reports count the votes recorded with no room under it)
        raise argparse.ArgumentTypeError(
            f"{UNKNOWN_ROOM!r} is what reports call a room nobody labelled; choose another"
        )
    return label


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors exit with status 2 through one ``affecta:`` line."""

    def error(self, message: str) -> Any:
        self.print_usage(sys.stderr)
        self.exit(2, f"affecta: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="affecta",
        description="Affecta-Context: a social robot that learns which of its behaviours "
        "fits the room it is in.",
    )
    parser.add_argument("--version", action="version", version=f"affecta {__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)"
    )
    add_config_option(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    import app.commands as commands

    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"app.commands.{info.name}")
        module.register(sub)
    return parser


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:  # (argparse keeps its subparsers here, and only here)
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def configure_logging(verbosity: int) -> None:
    level = logging.WARNING - 10 * min(verbosity, 2)
    logging.basicConfig(
        level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["stop-base"]:  # the robot may be moving: no other command's imports
        from app.emergency_stop import main as stop_base

        return stop_base(argv[1:])
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # said with the command's own usage (argparse would show the top level's)
        commands = _subcommands(parser)
        named = commands.get(getattr(args, "command", None) or "", parser)
        named.error(f"unrecognized arguments: {' '.join(extra)}")
    configure_logging(args.verbose)
    handler: Handler | None = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 2
    try:
        return call_handler(handler, args)
    except BrokenPipeError:  # `affecta status | head`: the reader had enough, not an error
        # Python's recipe: point stdout at devnull so the flush at exit cannot fail again
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


def call_handler(handler: Handler, args: argparse.Namespace) -> int:
    """Run a command's handler; the errors a user can fix become one line and status 2."""
    try:
        return handler(args)
    except ConfigError as exc:
        print(f"affecta: config error: {exc}", file=sys.stderr)
        return 2
    except UserError as exc:
        print(f"affecta: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        detail = str(exc)  # (a stuck tick says where it was stuck)
        print(f"affecta: interrupted{': ' + detail if detail else ''}", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
