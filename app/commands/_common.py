"""Helpers shared by the sub-commands: the config named on the command line, and SIGTERM
while a command starts the robot."""

from __future__ import annotations

import argparse
import dataclasses
import errno
import logging
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.config import Config, load_config
from app.stopping import StartupStop

if TYPE_CHECKING:
    from app.learning import Strategy
    from app.plugins import Plugins
    from app.store import Store

#: A stored map's dimension names and weights (:meth:`app.store.Store.map_layout`).
Layout = tuple[tuple[str, ...], tuple[float, ...]]

log = logging.getLogger(__name__)


def add_accept_changed_behaviors_option(p: argparse.ArgumentParser) -> None:
    """``--accept-changed-behaviors``, for the commands that go on from a store's votes."""
    p.add_argument(
        "--accept-changed-behaviors",
        action="store_true",
        help="go on from the stored votes although the behaviour table now shows some "
        "behaviours otherwise than when they were given (refused without it; their votes "
        "then count together)",
    )


def config_from_args(args: argparse.Namespace) -> Config:
    """The effective config: ``--config``, else ``$AFFECTA_CONFIG``, else the defaults."""
    return load_config(getattr(args, "config", None))


def plugins_for_state(config: Config, state: str | None) -> tuple[Plugins, Layout | None]:
    """The plugins, with their config sections judged as a run on the state directory would
    (``--state``, else ``$AFFECTA_STATE_DIR``, else the config's, else the user's): a
    section for an attribute no loaded plugin provides is fine while that store's map has the
    attribute (an uninstalled or broken plugin's leftover), and a ConfigError otherwise. Also
    the stored map's layout (None without a map)."""
    from app.map_attributes import layout_attributes
    from app.plugins import load_plugins
    from app.store import Store, StoreError, resolve_state_dir, store_path

    plugins = load_plugins(config, keep_unknown_sections=True)
    layout = None
    try:
        path = store_path(resolve_state_dir(state, config.store.state_dir, create=False))
        if path.is_file() and path.stat().st_size > 0:
            with Store.open(path, create=False, readonly=True) as store:
                layout = store.map_layout()
    except StoreError as exc:
        from app.cli import UserError

        raise UserError(str(exc)) from None
    plugins.check_sections(config, accepted=layout_attributes(layout))
    return plugins, layout


def strategy_for_store(store: Store, config: Config) -> Strategy:
    """The strategy that names a stored map's best behaviours (``map show``, ``report``,
    ``serve``): the one the store's latest interaction recorded, since that is what the robot
    that learned the map chose and performs by (an experiment's store is ``paper``'s, whatever
    the default config says), with the prior and parameters its run recorded (Thompson's best
    depends on the prior); the config's when the store has no interaction yet or names a
    strategy this version does not know, and the config's parameters where the run recorded
    none it can read."""
    from app.config import ConfigError, config_from_dict
    from app.learning import STRATEGIES, make_strategy

    latest = store.latest_learning()
    learning = config.learning
    if latest is None:
        return make_strategy(learning)
    recorded, stored = latest
    if recorded not in STRATEGIES:
        _warn_once(
            f"the store's interactions name strategy {recorded!r}, which this version does not "
            f"know; naming the best behaviours by the config's {learning.strategy!r}"
        )
        return make_strategy(learning)
    if stored is not None:
        try:
            learning = config_from_dict({"learning": stored}, source="the store's run").learning
        except ConfigError as exc:
            _warn_once(f"the store's run has a learning config this version cannot read: {exc}")
    return make_strategy(dataclasses.replace(learning, strategy=recorded))


_warned: set[str] = set()


@contextmanager
def store_failures_said(state: Path) -> Iterator[None]:
    """Around a running loop: the store failing under it (a full disk, the file gone) is one
    line naming it and exit 2, not a traceback (under systemd, a restart loop showing one).
    Every commit before it is in the store: a vote is acknowledged only once committed."""
    from app.cli import UserError
    from app.store import StoreError

    try:
        yield
    except StoreError as exc:
        raise UserError(f"{exc}; what was acknowledged before is in the store") from None
    except OSError as exc:  # the transition log's disk filled up before the store's
        if exc.errno != errno.ENOSPC:
            raise
        raise UserError(
            f"{state}: the disk is full ({exc.strerror}); "
            "what was acknowledged before is in the store"
        ) from None


def _warn_once(message: str) -> None:
    """Log ``message`` the first time only: ``affecta serve`` asks at every map request."""
    if message not in _warned:
        _warned.add(message)
        log.warning("%s", message)


class StartupSignals:
    """SIGTERM from the moment a command starts opening the robot until its loop takes over.

    The loop (:meth:`app.runtime.Runtime.run`) turns SIGTERM into a clean stop, but only once
    it runs. Before that, SIGTERM's default action would end the process on the spot: the
    robot opened and perhaps driving, the store open. Within this guard it raises
    :class:`SystemExit` (status 143) instead, so the command's ``finally`` blocks and
    :meth:`Runtime.open`'s own clean-up stop the robot and close the store. Once the loop
    has returned, :meth:`stopping` makes a further SIGTERM or Ctrl-C wait for the shutdown to
    finish rather than cut it short (a quick double Ctrl-C otherwise broke out of the close:
    a vote taken in the last moment was never written, and only the stop guard stopped the
    robot). Only the main thread can install handlers; elsewhere this does nothing.
    """

    def __init__(self) -> None:
        self._previous: dict[int, Any] = {}
        self._installed = False

    def __enter__(self) -> StartupSignals:
        if threading.current_thread() is threading.main_thread():
            self._previous = {
                signal.SIGTERM: signal.signal(signal.SIGTERM, self._raise),
                signal.SIGINT: signal.getsignal(signal.SIGINT),
            }
            self._installed = True
        return self

    def __exit__(self, *exc: object) -> None:
        if self._installed:
            for signo, handler in self._previous.items():
                signal.signal(signo, handler)
            self._installed = False

    def stopping(self) -> None:
        """The loop is over: let the shutdown run to its end whatever arrives."""
        if self._installed:
            signal.signal(signal.SIGTERM, self._wait)
            signal.signal(signal.SIGINT, self._wait)

    def _raise(self, signo: int, frame: Any) -> None:
        # once: a second signal must not cut short the clean-up this one starts
        signal.signal(signal.SIGTERM, self._wait)
        log.warning("signal %d while starting: stopping the robot and closing the store", signo)
        raise StartupStop(128 + signo)

    @staticmethod
    def _wait(signo: int, frame: Any) -> None:
        log.warning(
            "signal %d: already stopping; the store is being closed (to abandon that, kill -9: "
            "the stop guard then stops the robot)",
            signo,
        )
