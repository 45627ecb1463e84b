"""Starting the web pages (face, vote, dashboard) beside a running robot, for run and simulate."""

from __future__ import annotations

import dataclasses
import errno
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from app.cli import UserError
from app.config import Config, WebConfig

if TYPE_CHECKING:
    from app.runtime import Runtime
    from app.web.server import WebServer

log = logging.getLogger(__name__)


def start_web(config: Config, rt: Runtime, state: Path, *, fallback_port: bool) -> WebServer:
    """Serve the live pages for ``rt`` and print where; the caller stops the server.

    With ``fallback_port`` (simulation, where several runs may share a machine) a busy port
    is replaced by a free one, and said so; on the robot a busy port is an error, since the
    phone on the robot expects the configured address.
    """
    from app.store import store_path
    from app.web.server import WebServer

    def server(web_config: WebConfig) -> WebServer:
        return WebServer(
            rt.hub,
            rt.votebox,
            config=web_config,
            store_path=store_path(state),
            clock=rt.clock,
            best_rule=rt.services.strategy.best,  # the map page shows what the robot performs
        )

    web = server(config.web)
    try:
        urls = web.start()
    except OSError as exc:
        busy = isinstance(exc.__cause__, OSError) and exc.__cause__.errno == errno.EADDRINUSE
        if not (fallback_port and busy):
            raise UserError(f"web: {exc}") from None
        log.warning("web: port %d is busy; serving on a free port instead", config.web.port)
        web = server(dataclasses.replace(config.web, port=0))
        urls = web.start()
    print(web_pages_text(urls, web.token), file=sys.stderr)
    return web


def web_pages_text(urls: list[str], token: str | None) -> str:
    """Where the pages are, every address the server answers on, the LAN ones first (a phone
    cannot open 127.0.0.1); the face link carries the pairing token, as docs/web.md says."""
    local = ("http://127.0.0.1:", "http://localhost:", "http://[::1]:")
    ordered = sorted(urls, key=lambda u: u.startswith(local))  # (a stable sort: LAN first)
    face = f"?token={token}" if token else ""
    lines = ["web pages:", *(f"  {u}/face{face}  {u}/vote  {u}/dashboard" for u in ordered)]
    if token:
        lines.append(f"  pairing token {token} (the vote page asks for it)")
    return "\n".join(lines)
