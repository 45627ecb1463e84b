"""What a stop looks like when it arrives as an exception in the middle of someone's code.

Its own module, importing nothing, so the command line's signal guard can raise
:class:`StartupStop` without loading the sampling code, and every guard around code that is
not the app's (plugins, a ``[tree] factory``) can tell a stop from that code failing.
"""

from __future__ import annotations


class StartupStop(SystemExit):
    """SIGTERM while a command starts (:class:`app.commands._common.StartupSignals` raises
    it, status 143): a stop to pass on, where a plugin's own ``sys.exit()`` is its failure."""


def is_interrupt(exc: BaseException) -> bool:
    """Whether ``exc``, out of a plugin's code, is someone stopping the app (to pass on) rather
    than the plugin failing (to contain).

    A stop arrives as an exception raised from a signal handler in whatever code is running,
    a plugin's as much as the app's: Ctrl-C and the loop's SIGINT/SIGTERM handler raise
    :class:`KeyboardInterrupt` (:class:`app.runtime.StuckTick` for a tick stuck in a plugin),
    and while a command starts (the plugins loading) SIGTERM raises
    :class:`~app.stopping.StartupStop`. Anything else, ``asyncio.CancelledError``,
    ``GeneratorExit``, a plugin's own ``sys.exit()``, is the plugin's failure: a plugin must
    not be able to end the app, and a user must always be able to.
    """
    return isinstance(exc, KeyboardInterrupt | StartupStop)
