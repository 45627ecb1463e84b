"""The HTTP server behind the face, the vote page and the dashboard.

Standard library only (:class:`http.server.ThreadingHTTPServer`): nothing to install on the Pi,
and a handful of browsers is all a robot ever serves. Each request gets a thread; an event
stream (``/events``, server-sent events) holds its thread and reads its own bounded
:class:`~app.events.Subscription`, so a slow or vanished browser never blocks the robot (the
hub drops that subscriber's oldest events instead). Idle streams get a ``ping`` every
``heartbeat_s``; writing it to a dead client fails, and the stream is dropped. A page that
closes its stream is noticed within :data:`HANGUP_POLL_S`, so its slot is free again at once.
A device that drops off the network without closing is dropped once what was sent to it
stays unacknowledged for ``stream_timeout_s``. Streams are limited in all (``max_streams``)
and per other machine (``max_streams_per_client``), with a reserve for this machine, so no
device on the network can lock the others, or the robot's own screen, out of live updates.
Connections are limited the same way (:data:`MAX_CONNECTIONS`, per other machine
:data:`MAX_CONNECTIONS_PER_CLIENT`, a reserve for this one), and each request must arrive
whole within :data:`REQUEST_DEADLINE_S`, so idle or trickling clients cannot use up the
process's file descriptors or threads.

Every request is checked before anything happens, and a refusal is a 4xx JSON error
``{"error": "..."}`` that changed nothing. No endpoint can move the robot: the only write is a
vote, through :meth:`VoteBox.submit <app.votes.VoteBox.submit>` like every other vote source.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import http.server
import importlib.resources
import io
import json
import logging
import re
import resource
import select
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from app import __version__
from app.clock import Clock, MonotonicClock
from app.config import WebConfig, is_loopback_host
from app.events import Event, EventHub, Subscription
from app.learning import BestRule
from app.store import Store
from app.votes import CHOICES, VoteBox, VoteRefused
from app.web.api import StoreReader, to_json
from app.web.clockrate import ClockRate
from app.web.schema import QUESTION, QuestionBridge, question_data, refreshed_question
from app.web.security import (
    NETWORK_WINDOW_S,
    NETWORK_WRONG_TOKENS,
    SECURITY_HEADERS,
    TOKEN_HEADER,
    WRONG_TOKEN_PAUSE_S,
    HttpError,
    TokenGate,
    allowed_hosts,
    client_key,
    new_pairing_token,
)

log = logging.getLogger(__name__)

#: Page paths and the static file each serves.
PAGES: Mapping[str, str] = {
    "/": "index.html",
    "/face": "face.html",
    "/vote": "vote.html",
    "/dashboard": "dashboard.html",
}

#: Static assets by extension: the only files the server ever reads.
CONTENT_TYPES: Mapping[str, str] = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
}

API_GET = ("/api/state", "/api/map", "/api/votes", "/api/measurements", "/events")
VOTE_PATH = "/api/vote"
#: A question id as the vote box makes them ("q3"); always :meth:`re.Pattern.fullmatch`, since
#: ``$`` in a ``match`` also matches before a trailing newline ("q5\n" would pass).
_QUESTION_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")
_VOTE_KEYS = frozenset({"question_id", "choice", "token"})

#: Seconds a refused event stream is told to wait (``Retry-After``): slots free up as pages
#: close, which the server notices within :data:`HANGUP_POLL_S`.
STREAM_RETRY_AFTER_S = 5
#: How often an idle event stream checks whether its page hung up (seconds of real time).
HANGUP_POLL_S = 0.5

#: Connections served at once. Each holds a file descriptor and a thread, and the process has
#: 1024 descriptors under a systemd service's default soft limit: without a bound, one device
#: opening idle connections took them all (pages dead, the robot's own face too, and no file
#: left for the robot to reopen its serial port with). 256 leaves :data:`APP_FILES` and more.
MAX_CONNECTIONS = 256
#: Connections one other machine may hold at once (more are refused with 429 at once). A
#: browser opens up to 6 to a site, and each open page's event stream holds one more
#: (``max_streams_per_client``, 4 by default): 16 serves a phone with several pages open.
MAX_CONNECTIONS_PER_CLIENT = 16
#: Connections of :data:`MAX_CONNECTIONS` only this machine (and the named faces) may use:
#: however many devices connect, the robot's own screen gets in (its page, its stream, its
#: state and votes are a handful of connections; a local browser's tabs a few more).
LOCAL_CONNECTION_RESERVE = 32
#: Seconds a client has to send a whole request (its line, headers and body, or the next one
#: on a kept-alive connection); then it is answered 408 (silently closed if it sent nothing).
#: The socket timeout alone is per read, so a header trickled a line every few seconds held
#: its connection and thread for ever. A phone on weak Wi-Fi sends a vote in well under this.
REQUEST_DEADLINE_S = 10.0
#: Seconds the accept loop waits when accept() fails for want of descriptors or memory
#: (EMFILE, ENFILE, ENOBUFS, ENOMEM): the connection stays queued, so the listening socket
#: stays readable and the loop would otherwise spin at full CPU retrying it.
ACCEPT_BACKOFF_S = 0.1
#: Descriptors the app needs besides the web server's connections: the store (database and
#: journal), the serial port, the camera, the sound devices, the speech child's pipes, logs,
#: and files the libraries open. A generous guess; the open-file limit should leave this
#: much above :data:`MAX_CONNECTIONS` (checked at start, and by the tests against 1024).
APP_FILES = 256
#: accept() errors that mean "out of resources", not a bad connection.
_OUT_OF_RESOURCES = frozenset({errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM})


@dataclass(frozen=True)
class ServerLimits:
    """What the server allows beyond ``[web]``'s settings: the module's constants, which say
    why each is what it is; tests lower them instead of opening hundreds of sockets."""

    max_connections: int = MAX_CONNECTIONS
    max_connections_per_client: int = MAX_CONNECTIONS_PER_CLIENT
    local_connection_reserve: int = LOCAL_CONNECTION_RESERVE
    request_deadline_s: float = REQUEST_DEADLINE_S

    #: Wrong tokens the network may send in ``network_window_s`` (see app.web.security).
    network_wrong_tokens: int = NETWORK_WRONG_TOKENS
    network_window_s: float = NETWORK_WINDOW_S
    #: Seconds every token try from the network is then refused.
    wrong_token_pause_s: float = WRONG_TOKEN_PAUSE_S


def _load_static() -> dict[str, tuple[bytes, str]]:
    """Every file under ``app/web/static`` (package data), read once at start."""
    root = importlib.resources.files("app.web") / "static"
    files: dict[str, tuple[bytes, str]] = {}
    for entry in root.iterdir():
        suffix = Path(entry.name).suffix
        if entry.is_file() and suffix in CONTENT_TYPES:
            files[entry.name] = (entry.read_bytes(), CONTENT_TYPES[suffix])
    missing = {*PAGES.values(), "common.js", "style.css"} - set(files)
    if missing:
        raise RuntimeError(f"app/web/static is incomplete: missing {', '.join(sorted(missing))}")
    return files


def _refusal_status(reason: str) -> int:
    """The HTTP status for a :class:`VoteRefused` reason: 404 unknown question, else 409."""
    return 404 if reason.startswith("unknown question") else 409


def limit_unacknowledged(sock: socket.socket, seconds: float) -> bool:
    """Make ``sock`` fail once data it sent has gone unacknowledged for ``seconds``.

    A device whose network vanished (a phone off Wi-Fi) sends neither FIN nor reset, so
    :func:`hung_up` cannot see it, and writes only fill the send buffer while TCP retransmits,
    for about a quarter of an hour by Linux's default. TCP_USER_TIMEOUT (Linux) bounds that; the
    stream's heartbeat keeps data outstanding, so the next write after the limit fails. False
    where the platform has no such option: there the stream ends when TCP gives up.
    """
    option = getattr(socket, "TCP_USER_TIMEOUT", None)
    if option is None:
        return False
    try:
        sock.setsockopt(socket.IPPROTO_TCP, option, max(1, round(seconds * 1000)))
    except OSError as exc:
        log.debug("TCP_USER_TIMEOUT not set on an event stream: %s", exc)
        return False
    return True


def hung_up(sock: socket.socket) -> bool:
    """Whether the peer closed ``sock``: it reads as ready, yet there is nothing to read.

    An event stream's browser sends nothing after its request, so readable-but-empty means the
    page closed (or reset) the connection; without this check its slot stays taken until a
    write fails, a heartbeat or two later.
    """
    try:
        if hasattr(select, "poll"):  # (no FD_SETSIZE limit, unlike select.select)
            poller = select.poll()
            poller.register(sock, select.POLLIN)
            ready = bool(poller.poll(0))
        else:
            ready = bool(select.select([sock], [], [], 0)[0])
        return ready and sock.recv(1, socket.MSG_PEEK) == b""
    except (OSError, ValueError):  # reset, or already closed
        return True


def lan_addresses() -> list[str]:
    """This machine's non-loopback IPv4 addresses, best guess first (for printing the URLs)."""
    found: list[str] = []
    try:
        # Connecting a UDP socket sends nothing; it only makes the OS pick the outgoing address.
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.connect(("192.0.2.1", 9))
            found.append(probe.getsockname()[0])
    except OSError:
        pass
    with contextlib.suppress(OSError):
        found += socket.gethostbyname_ex(socket.gethostname())[2]
    out: list[str] = []
    for address in found:
        if address not in out and not is_loopback_host(address):
            out.append(address)
    return out


class WebServer:
    """Serves ``/face``, ``/vote``, ``/dashboard``, the JSON API and the event stream.

    ``votebox`` None makes a read-only server (``affecta serve --state DIR``: a stored run's
    dashboard, no voting). ``store_path`` is the robot's store file, read read-only for the map,
    votes and measurements. ``clock`` is the robot's clock: votes are timed with it, against the
    question's deadline, and its rate against real time is measured (:attr:`clock_rate`) so the
    pages count a question's time down at the simulation's pace. ``best_rule`` names a node's
    best behaviour on the map page: the robot's strategy's (see :func:`~app.web.api.map_data`);
    ``best_rule_for(store)``, for a stored run, looks it up in the store at each request.
    ``limits``: see :class:`ServerLimits` (the defaults, unless a test lowers them).
    """

    def __init__(
        self,
        hub: EventHub,
        votebox: VoteBox | None,
        *,
        config: WebConfig,
        store_path: Path | None = None,
        clock: Clock,
        gate_clock: Clock | None = None,
        best_rule: BestRule | None = None,
        best_rule_for: Callable[[Store], BestRule] | None = None,
        limits: ServerLimits | None = None,
    ) -> None:
        self.hub = hub
        self.limits = limits if limits is not None else ServerLimits()
        if not 0 <= self.limits.local_connection_reserve < self.limits.max_connections:
            raise ValueError("local_connection_reserve must leave other machines a connection")
        self.votebox = votebox
        self.config = config
        self.clock = clock
        self.reader = StoreReader(
            None if store_path is None else Path(store_path),
            best_rule=best_rule,
            best_rule_for=best_rule_for,
        )
        token = (config.token or new_pairing_token()) if config.token_required else None
        # the wrong-token limit is per real minute (``gate_clock``, for tests): a simulation's
        # clock runs hundreds of times faster, which would let a guesser try thousands a minute
        self.gate = TokenGate(
            token,
            clock=gate_clock if gate_clock is not None else MonotonicClock(),
            attempts_per_min=config.token_attempts_per_min,
            network_attempts=self.limits.network_wrong_tokens,
            network_window_s=self.limits.network_window_s,
            pause_s=self.limits.wrong_token_pause_s,
        )
        self.static = _load_static()
        self.loopback = is_loopback_host(config.host)
        self._httpd: _HTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._bridge: QuestionBridge | None = None
        self.clock_rate = ClockRate(clock)
        # each open stream and the client it counts against (None: this machine)
        self._streams: dict[Subscription, str | None] = {}
        self._per_client: collections.Counter[str] = collections.Counter()
        self._face_keys = frozenset(client_key(a) for a in config.face_addresses)
        self._streams_lock = threading.Lock()
        # open connections: all of them, and those of each other machine
        self._connections = 0
        self._connections_per_client: collections.Counter[str] = collections.Counter()
        self._connections_lock = threading.Lock()
        self._refused = 0  # connections refused since the last warning about it
        self._refused_said_at: float | None = None
        self._stopping = threading.Event()
        self._urls: list[str] = []

    # ---- lifecycle -------------------------------------------------------------------------

    @property
    def token(self) -> str | None:
        """The pairing token votes need, or None when none is required."""
        return self.gate.token

    @property
    def readonly(self) -> bool:
        return self.votebox is None

    @property
    def port(self) -> int:
        if self._httpd is None:
            raise RuntimeError("the web server is not running")
        return int(self._httpd.server_address[1])

    @property
    def urls(self) -> list[str]:
        """Base URLs people can open (empty until :meth:`start`)."""
        return list(self._urls)

    @property
    def url(self) -> str:
        """The first base URL (on this machine: ``http://127.0.0.1:PORT``)."""
        if not self._urls:
            raise RuntimeError("the web server is not running")
        return self._urls[0]

    def start(self) -> list[str]:
        """Bind, serve in a background thread, and return the base URLs."""
        if self._httpd is not None:
            raise RuntimeError("the web server is already running")
        raise_open_file_limit(self.limits.max_connections + APP_FILES)
        try:
            httpd = _HTTPServer(
                (self.config.host, self.config.port), _Handler, self, _family(self.config.host)
            )
        except OSError as exc:
            raise _cannot_serve(self.config, exc) from exc
        self._httpd = httpd
        self._stopping.clear()
        self.clock_rate.start()
        if self.votebox is not None:
            self._bridge = QuestionBridge(
                self.votebox, self.hub, self.clock, clock_rate=self.clock_rate.rate
            )
        port = self.port
        host = self.config.host
        if host in ("0.0.0.0", "::", ""):
            names = ["127.0.0.1", *lan_addresses()]
        else:
            names = [f"[{host}]" if ":" in host else host]
        self._urls = [f"http://{name}:{port}" for name in names]
        self._thread = threading.Thread(
            target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, name="affecta-web"
        )
        self._thread.daemon = True
        self._thread.start()
        token = "on" if self.token else "off"
        log.info("web server on %s (token %s)", ", ".join(self._urls), token)
        return self.urls

    def stop(self) -> None:
        """Close every event stream and stop serving; idempotent."""
        httpd = self._httpd
        if httpd is None:
            return
        self._stopping.set()
        with self._streams_lock:
            streams = list(self._streams)
        for sub in streams:
            sub.close()
        httpd.shutdown()
        httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self._bridge is not None:
            self._bridge.detach()
            self._bridge = None
        self.clock_rate.stop()
        self.reader.close()
        self._httpd = None
        self._thread = None
        self._urls = []

    def __enter__(self) -> WebServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- what the endpoints answer ---------------------------------------------------------

    @property
    def stream_count(self) -> int:
        with self._streams_lock:
            return len(self._streams)

    @property
    def connection_count(self) -> int:
        """Connections open now (accepted and not yet closed)."""
        with self._connections_lock:
            return self._connections

    @property
    def local_reserve(self) -> int:
        """Streams only this machine may open: one client's worth (at most half of them all),
        so however many devices on the network follow the robot, its own screen gets in."""
        return min(self.config.max_streams_per_client, self.config.max_streams // 2)

    def is_local_client(self, address: str) -> bool:
        """Whether a request from ``address`` comes from the robot's own screen: this machine,
        or a device ``face_addresses`` names (a phone used as the face)."""
        return is_loopback_host(address) or client_key(address) in self._face_keys

    def state(self, *, local: bool = False) -> dict[str, Any]:
        """``/api/state``: what the pages need to start: mode, voting, question, latest events.

        ``local`` (the request came from this machine: the robot's own screen) adds the
        pairing code, so the face on the robot can show it to the people in front of it.
        """
        now = self.clock.now()
        question: dict[str, Any] = {"open": False, "id": None}
        if self.votebox is not None:
            current = self.votebox.current
            answer = None if current is None else self.votebox.answer_for(current.id)
            question = question_data(current, answer, now=now, clock_rate=self.clock_rate.rate())
        latest = {
            kind: {"seq": ev.seq, "at": ev.at, "data": dict(ev.data)}
            for kind, ev in self.hub.latest().items()
        }
        state: dict[str, Any] = {
            "version": __version__,
            "mode": "stored" if self.readonly else "live",
            "voting": not self.readonly,
            "token_required": self.gate.required,
            "store": self.reader.configured,
            "heartbeat_s": self.config.heartbeat_s,
            "now": now,
            "question": question,
            "latest": latest,
        }
        if local and self.gate.token is not None and not self.readonly:
            state["pairing_code"] = self.gate.token
        return state

    def vote(self, body: Mapping[str, Any], *, header_token: str | None, client: str) -> Any:
        """Check and submit one vote; raise :class:`HttpError` saying why it was refused."""
        if self.votebox is None:
            raise HttpError(403, "this server shows a stored run: voting is off")
        unknown = sorted(set(body) - _VOTE_KEYS)
        if unknown:
            raise HttpError(400, f"unknown field {unknown[0]!r} (a vote has question_id, choice)")
        field_token = body.get("token")
        if field_token is not None and not isinstance(field_token, str):
            raise HttpError(400, "token must be a string")
        self.gate.check(client, header_token or field_token, local=self.is_local_client(client))
        question_id, choice = body.get("question_id"), body.get("choice")
        if not isinstance(question_id, str) or not _QUESTION_ID.fullmatch(question_id):
            raise HttpError(400, "question_id must be the id of the question shown, like 'q3'")
        if choice not in CHOICES:
            raise HttpError(400, f"choice must be 'first' or 'second', got {choice!r}")
        try:
            answer = self.votebox.submit(question_id, choice, source="web", now=self.clock.now())
        except VoteRefused as exc:
            raise HttpError(_refusal_status(str(exc)), str(exc)) from None
        return {
            "accepted": True,
            "question_id": answer.question_id,
            "choice": answer.choice,
            "winner": answer.winner,
        }

    # ---- event streams ---------------------------------------------------------------------

    def _open_stream(self, client: str) -> Subscription:
        """A subscription for one more stream to ``client``, or :class:`HttpError` saying why not.

        Another machine may hold ``max_streams_per_client`` streams (then 429), and all other
        machines together ``max_streams`` less :attr:`local_reserve` (then 503): a device that
        opens page after page, with no token needed to follow the robot, must not take every
        slot. This machine is limited by ``max_streams`` alone (a local browser's tabs, and the
        robot's own face, all share one address).
        """
        retry = (("Retry-After", str(STREAM_RETRY_AFTER_S)),)
        key = None if self.is_local_client(client) else client_key(client)
        config = self.config
        with self._streams_lock:
            if self._stopping.is_set():
                raise HttpError(503, "the server is stopping")
            if key is not None:
                if self._per_client[key] >= config.max_streams_per_client:
                    raise HttpError(
                        429,
                        f"this device already follows the robot on {self._per_client[key]} "
                        "pages; close one",
                        headers=retry,
                    )
                if self._per_client.total() >= config.max_streams - self.local_reserve:
                    raise HttpError(
                        503, "too many devices are following the robot; try later", headers=retry
                    )
            if len(self._streams) >= config.max_streams:
                raise HttpError(
                    503, "too many pages are following the robot; close one", headers=retry
                )
            sub = self.hub.subscribe()
            self._streams[sub] = key
            if key is not None:
                self._per_client[key] += 1
            return sub

    def _close_stream(self, sub: Subscription) -> None:
        """Free the stream's slot (and its client's)."""
        sub.close()
        with self._streams_lock:
            key = self._streams.pop(sub, None)
            if key is not None:
                self._per_client[key] -= 1
                if self._per_client[key] <= 0:
                    del self._per_client[key]  # (a scan of addresses leaves nothing behind)

    # ---- connections -----------------------------------------------------------------------

    def _admit(self, address: str) -> str | None:
        """Count one more connection from ``address``, or raise :class:`HttpError` (429, 503)
        saying why not; the key to give :meth:`_release` when it closes (None: this machine).

        As for streams, another machine may hold :attr:`ServerLimits.max_connections_per_client`
        and all of them together :attr:`~ServerLimits.max_connections` less the local reserve;
        this machine and the named faces only :attr:`~ServerLimits.max_connections`.
        """
        limits = self.limits
        retry = (("Retry-After", str(STREAM_RETRY_AFTER_S)),)
        key = None if self.is_local_client(address) else client_key(address)
        with self._connections_lock:
            refusal: HttpError | None = None
            if self._connections >= limits.max_connections:
                refusal = HttpError(503, "the robot is serving too many connections; try later")
            elif key is not None:
                if self._connections_per_client[key] >= limits.max_connections_per_client:
                    refusal = HttpError(
                        429,
                        f"this device has {self._connections_per_client[key]} connections open "
                        "to the robot; close some pages",
                    )
                elif (
                    self._connections_per_client.total()
                    >= limits.max_connections - limits.local_connection_reserve
                ):
                    refusal = HttpError(503, "too many devices are connected to the robot")
            if refusal is None:
                self._connections += 1
                if key is not None:
                    self._connections_per_client[key] += 1
                return key
            self._refused += 1
            now = time.monotonic()
            say = self._refused_said_at is None or now - self._refused_said_at >= 60.0
            if say:
                count, self._refused, self._refused_said_at = self._refused, 0, now
        if say:  # (once a minute at most: a flood of refusals must not flood the journal)
            log.warning(
                "refused %d connection(s) since the last such warning, this one from %s: %s "
                "(%d open)",
                count,
                client_key(address),
                refusal.message,
                self.connection_count,
            )
        raise HttpError(refusal.status, refusal.message, headers=retry)

    def _release(self, key: str | None) -> None:
        """A connection :meth:`_admit` counted has closed."""
        with self._connections_lock:
            self._connections -= 1
            if key is not None:
                self._connections_per_client[key] -= 1
                if self._connections_per_client[key] <= 0:
                    del self._connections_per_client[key]

    def _replay(self) -> list[Event]:
        """The latest event of each kind, oldest first, for a stream that (re)connects; an
        open question's time left is brought up to now (see :func:`refreshed_question`)."""
        out: list[Event] = []
        for event in sorted(self.hub.latest().values(), key=lambda e: e.seq):
            if event.kind == QUESTION and event.data.get("open") is True:
                data = refreshed_question(
                    event.data, now=self.clock.now(), clock_rate=self.clock_rate.rate()
                )
                event = Event(event.seq, event.kind, event.at, data)
            out.append(event)
        return out


def _netloc(url: str) -> str | None:
    """The host[:port] of a URL, lower case; None for one that cannot be parsed."""
    try:
        return urlsplit(url).netloc.lower()
    except ValueError:
        return None


def sse_message(event: Event) -> bytes:
    """One server-sent event: ``id`` is the hub's sequence number, data the JSON of the event."""
    data = to_json({"kind": event.kind, "seq": event.seq, "at": event.at, "data": event.data})
    return b"id: %d\ndata: %s\n\n" % (event.seq, data)


def check_can_serve(config: WebConfig) -> None:
    """OSError (as :meth:`WebServer.start` says it) when ``config``'s address cannot be bound
    now: a check a command makes before it opens the robot, so a busy port does not cost a
    handshake and a run recorded for nothing. (Another program may still take the port
    between this and the start, which then fails as before.)"""
    probe = socket.socket(_family(config.host), socket.SOCK_STREAM)
    try:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # (as the server binds)
        probe.bind((config.host, config.port))
    except OSError as exc:
        raise _cannot_serve(config, exc) from exc
    finally:
        probe.close()


def raise_open_file_limit(wanted: int) -> int:
    """Raise this process's soft limit on open files to its hard limit; return the soft limit.

    A systemd service starts with a soft limit of 1024 (the hard limit is far higher, and the
    soft one is only kept low for programs that use select()); the server's connections are
    bounded well under it (:data:`MAX_CONNECTIONS`), but the rest of the robot's files should
    not depend on that margin alone. A limit below ``wanted`` (the server's connections and
    :data:`APP_FILES`) is logged as a warning.
    """
    unlimited = resource.RLIM_INFINITY
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != unlimited and (hard == unlimited or soft < hard):
        # (an unlimited hard limit, as on macOS: ask for what is wanted, which is allowed)
        target = max(soft, wanted) if hard == unlimited else hard
        if target > soft:
            try:
                resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
                soft = target
            except (ValueError, OSError) as exc:
                log.debug("open-file limit left at %d: %s", soft, exc)
    if soft != unlimited and soft < wanted:
        log.warning(
            "the open-file limit is %d: the web server's connections and the robot's own files "
            "want %d (LimitNOFILE= in the service unit, ulimit -n in a shell)",
            soft,
            wanted,
        )
    return int(soft)


def _refuse_connection(sock: socket.socket, refusal: HttpError) -> None:
    """Answer a connection that is not admitted, from the accept loop, without blocking it:
    what the client sent so far is read and dropped (closing with unread data would reset
    the connection, and the client could lose the answer), then a short JSON error is sent."""
    body = to_json({"error": refusal.message})
    lines = [
        f"HTTP/1.1 {refusal.status} {HTTPStatus(refusal.status).phrase}",
        "Content-Type: application/json; charset=utf-8",
        f"Content-Length: {len(body)}",
        *(f"{name}: {value}" for name, value in (*SECURITY_HEADERS, *refusal.headers)),
        "Cache-Control: no-store",
        "Connection: close",
    ]
    with contextlib.suppress(OSError):
        sock.setblocking(False)
        with contextlib.suppress(BlockingIOError, InterruptedError):
            for _ in range(4):  # (bounded: a client that keeps sending is not waited on)
                if not sock.recv(65536):
                    break
        sock.send(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + body)


class _RequestDeadline(TimeoutError):
    """The client did not send its whole request within :attr:`ServerLimits.request_deadline_s`."""


class _DeadlineReader(socket.SocketIO):
    """The handler's socket reader: every read waits at most until the request's deadline
    (:attr:`_Handler.deadline`), so a request trickled in byte by byte ends there too."""

    def __init__(self, sock: socket.socket, handler: _Handler) -> None:
        super().__init__(sock, "rb")
        self._handler = handler

    def readinto(self, buffer: Any) -> int | None:
        handler = self._handler
        deadline = handler.deadline
        if deadline is None:
            return super().readinto(buffer)
        left = deadline - time.monotonic()
        if left <= 0:
            handler.deadline_passed = True
            raise _RequestDeadline("the request did not arrive in time")
        sock = self._sock  # type: ignore[attr-defined]
        sock.settimeout(min(left, handler.timeout))
        try:
            got = super().readinto(buffer)
        except TimeoutError:
            if time.monotonic() >= deadline:
                handler.deadline_passed = True
                raise _RequestDeadline("the request did not arrive in time") from None
            raise
        finally:
            sock.settimeout(handler.timeout)
        if got:
            handler.request_bytes += got
        return got


def _family(host: str) -> socket.AddressFamily:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


def _cannot_serve(config: WebConfig, exc: OSError) -> OSError:
    return OSError(f"cannot serve on {config.host}:{config.port}: {exc.strerror or exc}")


class _HTTPServer(http.server.ThreadingHTTPServer):
    daemon_threads = True
    #: Connections waiting to be accepted: socketserver's 5 timed a burst of clients out (a
    #: class of phones opening the vote page at once).
    request_queue_size = 128
    block_on_close = False  # stop() ends the streams itself; never wait on a slow client

    def __init__(
        self, address: tuple[str, int], handler: type, app: WebServer, family: int
    ) -> None:
        self.app = app
        self.address_family = family
        self._out_of_files_said_at: float | None = None
        super().__init__(address, handler)

    def get_request(self) -> tuple[socket.socket, Any]:
        """accept(), but out of descriptors (or memory) it waits :data:`ACCEPT_BACKOFF_S`
        before the loop tries again, instead of spinning on a socket that stays readable."""
        try:
            return super().get_request()
        except OSError as exc:
            if exc.errno in _OUT_OF_RESOURCES:
                now = time.monotonic()
                if self._out_of_files_said_at is None or now - self._out_of_files_said_at >= 60:
                    self._out_of_files_said_at = now
                    log.warning("the web server cannot accept a connection: %s", exc)
                self.app._stopping.wait(ACCEPT_BACKOFF_S)
            raise

    def process_request(self, request: Any, client_address: Any) -> None:
        """Count the connection (or refuse it at once, see :meth:`WebServer._admit`) and serve
        it in a thread of its own, which frees its count when it ends."""
        try:
            key = self.app._admit(client_address[0])
        except HttpError as refusal:
            _refuse_connection(request, refusal)
            self.shutdown_request(request)
            return
        thread = threading.Thread(
            target=self._serve, args=(request, client_address, key), name="affecta-web-client"
        )
        thread.daemon = True
        try:
            thread.start()
        except BaseException:
            self.app._release(key)
            raise

    def _serve(self, request: Any, client_address: Any, key: str | None) -> None:
        try:
            self.process_request_thread(request, client_address)
        finally:
            self.app._release(key)


class _Handler(http.server.BaseHTTPRequestHandler):
    """One request. Answers only the routes above; everything else is a JSON 4xx."""

    server: _HTTPServer
    raw_requestline: bytes  # (set by the base class; typeshed does not declare it)
    server_version = "affecta-web"
    sys_version = ""
    #: Socket timeout: a client that stops reading is dropped after this long (one that stops
    #: sending, at its request's deadline: :attr:`ServerLimits.request_deadline_s`).
    timeout = 10
    #: When the request being read must have arrived (None once it has been handled).
    deadline: float | None = None
    #: Whether reading the request ran past its deadline.
    deadline_passed = False
    #: Bytes read from the socket for the request being read.
    request_bytes = 0

    # ---- plumbing --------------------------------------------------------------------------

    @property
    def app(self) -> WebServer:
        return self.server.app

    def setup(self) -> None:
        """The base class's setup, but requests are read through a :class:`_DeadlineReader`."""
        super().setup()
        self.rfile.close()  # (the base class's reader; the socket stays open)
        self.rfile = io.BufferedReader(_DeadlineReader(self.connection, self))

    def handle_one_request(self) -> None:
        """One request, read within its deadline; one that misses it is answered 408 (or, if
        nothing of it came, as on an idle kept-alive connection, closed without a word)."""
        self.deadline = time.monotonic() + self.app.limits.request_deadline_s
        self.deadline_passed = False
        self.request_bytes = 0
        # (what a 408 sent before the request line was read needs; parse_request sets them)
        self.command, self.requestline = "", ""
        self.request_version = self.default_request_version
        try:
            super().handle_one_request()
        finally:
            self.deadline = None
        if self.deadline_passed:
            self.close_connection = True
            if self.request_bytes:
                seconds = self.app.limits.request_deadline_s
                self.send_error(408, f"the request did not arrive within {seconds:g} s")

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s %s", self.address_string(), format % args)

    def _headers(self, status: int, content_type: str, length: int | None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        if length is not None:
            self.send_header("Content-Length", str(length))
        for name, value in SECURITY_HEADERS:
            self.send_header(name, value)
        self.send_header("Cache-Control", "no-store")

    def _send(self, status: int, body: bytes, content_type: str, extra: tuple = ()) -> None:
        self._headers(status, content_type, len(body))
        for name, value in extra:
            self.send_header(name, value)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, value: Any, extra: tuple = ()) -> None:
        self._send(status, to_json(value), "application/json; charset=utf-8", extra)

    def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
        """Malformed requests the base class refuses (400, 414, 431, 501) also get JSON."""
        self.log_error("code %d, message %s", code, message)
        text = message or HTTPStatus(code).phrase
        self.close_connection = True
        # The base class refuses a bad version before it knows one, as HTTP/0.9, which has no
        # status line or headers; answer as 1.0 so the client sees the status and the JSON.
        if self.request_version == "HTTP/0.9":
            self.request_version = "HTTP/1.0"
        with contextlib.suppress(OSError):
            self._json(code, {"error": text})

    def parse_request(self) -> bool:
        """The base class's parsing, but HTTP/0.9 (no headers, so no Host) is refused.

        A bare two-word request line ("GET /face") is refused before the base class reads
        headers: an HTTP/0.9 client sends none, and would wait for the socket timeout with no
        answer while the base class waited for a blank line that never comes.
        """
        words = str(self.raw_requestline, "iso-8859-1").rstrip("\r\n").split()
        if len(words) == 2:  # (the base class takes exactly this as HTTP/0.9)
            self.command = ""
            self.request_version = "HTTP/0.9"
            self.requestline = " ".join(words)
            self.send_error(400, "HTTP/0.9 is not supported: send HTTP/1.0 or 1.1")
            return False
        if not super().parse_request():
            return False
        if self.request_version == "HTTP/0.9":  # ("GET / HTTP/0.9", with headers after it)
            self.send_error(400, "HTTP/0.9 is not supported: send HTTP/1.0 or 1.1")
            return False
        return True

    def _fail(self, error: HttpError) -> None:
        self._json(error.status, {"error": error.message}, error.headers)

    def _path(self) -> str:
        try:
            return urlsplit(self.path).path
        except ValueError:  # e.g. "http://[x": an absolute URL with a broken IPv6 host
            raise HttpError(400, f"malformed request target {self.path[:80]!r}") from None

    def _check_host(self) -> None:
        """On loopback, answer only to a loopback Host (a rebound DNS name gets 403)."""
        if not self.app.loopback:
            return
        host = (self.headers.get("Host") or "").lower()
        if host not in allowed_hosts(self.app.config.host, self.app.port):
            raise HttpError(403, f"this server answers only to this machine, not Host {host!r}")

    def _allowed(self, path: str) -> str | None:
        if path == VOTE_PATH:
            return "POST"
        if path == "/events":  # (a stream: HEAD would only hold a connection open)
            return "GET"
        if path in PAGES or path in API_GET or path.startswith("/static/"):
            return "GET, HEAD"
        return None

    # ---- methods ---------------------------------------------------------------------------

    def do_GET(self) -> None:
        try:
            self._check_host()
            self._get(self._path())
        except HttpError as exc:
            self._fail(exc)
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            log.debug("client %s went away", self.address_string())

    def do_HEAD(self) -> None:
        try:
            path = self._path()
        except HttpError as exc:
            self._fail(exc)
            return
        if path == "/events":
            self._fail(HttpError(405, "the event stream is GET only", headers=(("Allow", "GET"),)))
            return
        self.do_GET()

    def do_POST(self) -> None:
        try:
            self._check_host()
            path = self._path()
            if path != VOTE_PATH:
                allowed = self._allowed(path)
                if allowed is None:
                    raise HttpError(404, f"no such endpoint {path!r}")
                raise HttpError(405, f"{path} takes {allowed}", headers=(("Allow", allowed),))
            self._post_vote()
        except HttpError as exc:
            self._fail(exc)
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            log.debug("client %s went away", self.address_string())

    def _not_allowed(self) -> None:
        try:
            path = self._path()
        except HttpError as exc:
            self._fail(exc)
            return
        allowed = self._allowed(path)
        if allowed is None:
            self._fail(HttpError(404, f"no such endpoint {path!r}"))
        else:
            self._fail(
                HttpError(
                    405,
                    f"{self.command} is not allowed on {path} (use {allowed})",
                    headers=(("Allow", allowed),),
                )
            )

    do_PUT = do_DELETE = do_PATCH = do_OPTIONS = do_TRACE = do_CONNECT = _not_allowed

    # ---- GET -------------------------------------------------------------------------------

    def _get(self, path: str) -> None:
        app = self.app
        if path in PAGES:
            body, ctype = app.static[PAGES[path]]
            self._send(200, body, ctype)
        elif path.startswith("/static/"):
            name = path[len("/static/") :]
            if name not in app.static or name.endswith(".html"):
                raise HttpError(404, f"no such file {name!r}")
            body, ctype = app.static[name]
            self._send(200, body, ctype)
        elif path == "/api/state":
            self._json(200, app.state(local=app.is_local_client(self.client_address[0])))
        elif path == "/api/map":
            data = self._from_store(app.reader.map, "no map has been stored yet")
            self._json(200, data)
        elif path == "/api/votes":
            self._json(200, self._from_store(app.reader.votes, "no store yet"))
        elif path == "/api/measurements":
            limit = self._limit()
            self._json(200, self._from_store(lambda: app.reader.measurements(limit), "no store"))
        elif path == "/events":
            self._stream()
        elif path == VOTE_PATH:
            raise HttpError(405, "a vote is a POST", headers=(("Allow", "POST"),))
        else:
            raise HttpError(404, f"no such page {path!r}")

    def _from_store(self, read: Any, missing: str) -> Any:
        if not self.app.reader.configured:
            raise HttpError(404, "this server has no store")
        data = read()
        if data is None:
            raise HttpError(404, missing)
        return data

    def _limit(self) -> int:
        query = parse_qs(urlsplit(self.path).query)
        values = query.get("limit", ["50"])
        try:
            limit = int(values[-1])
        except ValueError:
            raise HttpError(400, f"limit must be an integer 1..1000, got {values[-1]!r}") from None
        if not 1 <= limit <= 1000:
            raise HttpError(400, f"limit must be an integer 1..1000, got {limit}")
        return limit

    def _stream(self) -> None:
        """The live event stream: the latest event of each kind, then every new one."""
        app = self.app
        sub = app._open_stream(self.client_address[0])
        try:
            limit_unacknowledged(self.connection, app.config.stream_timeout_s)
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream; charset=utf-8")
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Accel-Buffering", "no")
            for name, value in SECURITY_HEADERS:
                self.send_header(name, value)
            self.end_headers()
            # Reconnect quickly after a blip; then the current state, oldest kind first.
            out = [b"retry: 1000\n\n"]
            sent: dict[str, int] = {}
            for latest in app._replay():
                out.append(sse_message(latest))
                sent[latest.kind] = latest.seq
            self.wfile.write(b"".join(out))
            self.wfile.flush()
            heartbeat = app.config.heartbeat_s
            last_write = next_check = time.monotonic()
            done_sending = False  # the peer shut its side: closed, or only half (nc -N)
            while not app._stopping.is_set():
                now = time.monotonic()
                if now >= next_check:
                    next_check = now + HANGUP_POLL_S
                    if done_sending or hung_up(self.connection):
                        # Nothing more to read can mean a closed page or a client that only
                        # stopped sending: a ping tells them apart. To a closed socket the
                        # first write still succeeds and draws a reset, so the next one fails
                        # and frees the slot within a poll or two; a half-closed client that
                        # still reads keeps its stream.
                        done_sending = True
                        self.wfile.write(b"event: ping\ndata: {}\n\n")
                        self.wfile.flush()
                        last_write = now
                wait = min(next_check, last_write + heartbeat) - now
                event = sub.get(timeout=max(0.0, wait))
                if event is None:
                    if sub.closed:
                        break
                    if time.monotonic() - last_write < heartbeat:
                        continue
                    # A named event, not a comment: the page sees it and knows the link lives.
                    self.wfile.write(b"event: ping\ndata: {}\n\n")
                elif event.seq > sent.get(event.kind, 0):
                    self.wfile.write(sse_message(event))
                else:
                    continue
                self.wfile.flush()
                last_write = time.monotonic()
        except (BrokenPipeError, ConnectionResetError, TimeoutError, OSError) as exc:
            log.debug("event stream to %s ended: %s", self.address_string(), exc)
        finally:
            app._close_stream(sub)
            self.close_connection = True

    # ---- POST /api/vote --------------------------------------------------------------------

    def _post_vote(self) -> None:
        app = self.app
        ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
        if ctype != "application/json":
            raise HttpError(415, f"a vote is JSON (Content-Type: application/json), not {ctype!r}")
        if self.headers.get("Transfer-Encoding"):
            self.close_connection = True
            raise HttpError(411, "send the vote with a Content-Length, not chunked")
        length_text = self.headers.get("Content-Length")
        if length_text is None:
            raise HttpError(411, "a vote needs a Content-Length header")
        try:
            length = int(length_text)
        except ValueError:
            raise HttpError(400, f"bad Content-Length {length_text!r}") from None
        if length < 0:
            raise HttpError(400, f"bad Content-Length {length_text!r}")
        if length > app.config.max_body_bytes:
            self.close_connection = True  # never read a body this big
            raise HttpError(413, f"a vote is at most {app.config.max_body_bytes} bytes")
        origin = self.headers.get("Origin")
        if origin is not None and _netloc(origin) != (self.headers.get("Host") or "").lower():
            raise HttpError(403, "votes from another site's page are refused")
        raw = self.rfile.read(length)
        if len(raw) < length:  # the client shut its side: what came is not the whole vote
            self.close_connection = True
            raise HttpError(
                400, f"the body ended after {len(raw)} of its {length} bytes (Content-Length)"
            )
        try:
            body = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
            # (RecursionError: a small body of thousands of nested brackets)
            raise HttpError(400, "the body is not valid JSON") from None
        if not isinstance(body, dict):
            raise HttpError(400, "a vote is a JSON object {question_id, choice}")
        result = app.vote(
            body, header_token=self.headers.get(TOKEN_HEADER), client=self.client_address[0]
        )
        self._json(200, result)
