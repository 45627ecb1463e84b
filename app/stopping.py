"""The exception a stop asked for while a command starts arrives as.

Its own module, importing nothing, so the command line's signal guard can raise it without
loading the sampling code, and the plugin guards can tell it from a plugin's ``sys.exit()``.
"""

from __future__ import annotations


class StartupStop(SystemExit):
    """SIGTERM while a command starts (:class:`app.commands._common.StartupSignals` raises
    it, status 143): a stop to pass on, where a plugin's own ``sys.exit()`` is its failure."""
