"""``affecta serve --state DIR``: the dashboard of a stored run, in the browser.

For looking at what a robot learned after the fact (or from another machine while it runs):
the map, the votes and the measurements come from the store through a read-only connection,
and the server takes no votes, since there is no question to answer. It binds where ``[web]``
says (this machine only by default) and runs until Ctrl-C.
"""

from __future__ import annotations

import argparse
import dataclasses
import threading

from app.cli import UserError, add_config_option, add_state_option
from app.commands._common import config_from_args, strategy_for_store
from app.store import Store, StoreError, resolve_state_dir, store_path


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "serve", help="serve the dashboard of a stored run in the browser (read-only)"
    )
    add_state_option(parser)
    add_config_option(parser)
    parser.add_argument("--host", help="address to bind (default: [web] host, 127.0.0.1)")
    parser.add_argument(
        "--port", type=int, help="TCP port (default: [web] port; 0 picks a free one)"
    )
    parser.set_defaults(handler=_serve)


def _serve(args: argparse.Namespace) -> int:
    from app.clock import MonotonicClock
    from app.events import EventHub
    from app.web import WebServer

    config = config_from_args(args)
    web = config.web
    changes = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
    if changes:
        try:
            web = dataclasses.replace(web, **changes)
        except ValueError as exc:
            raise UserError(f"--host/--port: {exc}") from None
    if not 0 <= web.port <= 65535:
        raise UserError(f"--port must be 0..65535, got {web.port}")
    try:
        state_dir = resolve_state_dir(args.state, config.store.state_dir, create=False)
    except StoreError as exc:
        raise UserError(str(exc)) from None
    path = store_path(state_dir)
    if not path.is_file():
        raise UserError(f"no store in {state_dir} (run affecta simulate --state {state_dir} first)")
    try:
        Store.open(path, create=False, readonly=True).close()
    except StoreError as exc:
        raise UserError(str(exc)) from None
    server = WebServer(
        EventHub(),
        None,
        config=web,
        store_path=path,
        clock=MonotonicClock(),
        # what the stored robot performs by, looked up at each request: it may change while
        # the robot runs (serve is how another machine watches it)
        best_rule_for=lambda store: strategy_for_store(store, config).best,
    )
    try:
        urls = server.start()
    except OSError as exc:
        raise UserError(str(exc)) from None
    print(f"serving the stored run in {path} (read-only: no voting)")
    for url in urls:
        print(f"  dashboard: {url}/dashboard")
    print("press Ctrl-C to stop", flush=True)
    try:
        threading.Event().wait()
    finally:
        server.stop()
    return 0
