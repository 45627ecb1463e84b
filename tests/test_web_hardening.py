"""The web server against clients that misbehave on purpose or by accident: malformed ids and
request lines, bodies that never arrive, slow and idle connections by the hundred, token
guessers that rotate their addresses, and a vote that races the tree closing its question.

Real sockets against a real :class:`~app.web.WebServer` on this machine; limits are lowered
through :class:`~app.web.server.ServerLimits` so no test needs a thousand sockets. Waits are
bounded (socket timeouts, joins), never asserted on.
"""

from __future__ import annotations

import json
import socket
import threading
from typing import Any

import pytest
from test_web_server import Client, Stream, ask, make_server

from app.clock import VirtualClock
from app.events import Event, EventHub
from app.votes import VoteBox
from app.web.schema import QUESTION


@pytest.fixture()
def clock() -> VirtualClock:
    return VirtualClock(100.0)


@pytest.fixture()
def hub() -> EventHub:
    return EventHub()


@pytest.fixture()
def votebox() -> VoteBox:
    return VoteBox()


def read_reply(sock: socket.socket) -> bytes:
    """Everything the server sends until it closes (or the socket's timeout: then what came)."""
    chunks = []
    try:
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    except (TimeoutError, ConnectionResetError):
        pass
    return b"".join(chunks)


def status_and_json(reply: bytes) -> tuple[int, Any]:
    """The status and JSON body of a raw HTTP reply (AssertionError when there is none)."""
    assert reply.startswith(b"HTTP/1."), f"no HTTP reply, got {reply[:80]!r}"
    head, _, body = reply.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body)


# ---- small protocol faults ----------------------------------------------------------------


def test_a_question_id_with_a_trailing_newline_is_refused(
    hub: EventHub, votebox: VoteBox, clock: VirtualClock
) -> None:
    """``$`` matches before a final newline: "q1\\n" passed the id check."""
    with make_server(hub, votebox, clock) as server:
        question = ask(votebox, clock)
        status, data = Client(server).vote({"question_id": question.id + "\n", "choice": "first"})
        assert status == 400 and "question_id" in data["error"]
        assert votebox.answer_for(question.id) is None


def test_a_bare_http_0_9_request_line_gets_a_json_400_at_once(
    hub: EventHub, votebox: VoteBox, clock: VirtualClock
) -> None:
    """An HTTP/0.9 client sends its line and nothing more; it used to wait out the socket
    timeout (10 s) for headers and was dropped with no answer."""
    with make_server(hub, votebox, clock) as server:
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as sock:
            sock.sendall(b"GET /face\r\n")  # and keeps the connection open, sending nothing
            status, data = status_and_json(read_reply(sock))
        assert status == 400 and "HTTP/0.9" in data["error"]


def test_a_vote_body_cut_short_of_its_content_length_is_refused(
    hub: EventHub, votebox: VoteBox, clock: VirtualClock
) -> None:
    """A client that shuts its side after part of the body it announced: the part was taken
    as the whole vote (here it happens to be a complete JSON vote, so it was counted)."""
    with make_server(hub, votebox, clock) as server:
        question = ask(votebox, clock)
        body = json.dumps({"question_id": question.id, "choice": "first"}).encode()
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as sock:
            sock.sendall(
                b"POST /api/vote HTTP/1.1\r\nHost: 127.0.0.1:%d\r\n"
                b"Content-Type: application/json\r\nContent-Length: %d\r\n\r\n%s"
                % (server.port, len(body) + 10, body)
            )
            sock.shutdown(socket.SHUT_WR)
            status, data = status_and_json(read_reply(sock))
        assert status == 400 and "Content-Length" in data["error"]
        assert votebox.answer_for(question.id) is None


# ---- a vote racing the close -----------------------------------------------------------------


class PausingHub(EventHub):
    """A hub that holds the first answered-question event at its door until released: the web
    thread preempted between reading the vote box's state and publishing it."""

    def __init__(self) -> None:
        super().__init__()
        self.armed = False
        self.paused = threading.Event()
        self.release = threading.Event()
        #: Set once another question event got past the held one, or someone waits to
        #: publish one (:class:`WatchedLock`): either way the race has been run.
        self.overtaken = threading.Event()

    def publish(self, kind: str, at: float, **data: Any) -> Event:
        if kind == QUESTION and self.armed and data.get("answered") is True:
            self.armed = False
            self.paused.set()
            assert self.release.wait(10), "never released"
        if kind == QUESTION and data.get("open") is False and self.paused.is_set():
            self.overtaken.set()
        return super().publish(kind, at, **data)


class WatchedLock:
    """A lock that says when someone starts waiting for it (so a test can tell, without a
    sleep, that a thread has reached it)."""

    def __init__(self, waiting: threading.Event) -> None:
        self._lock = threading.Lock()
        self._waiting = waiting

    def __enter__(self) -> WatchedLock:
        if not self._lock.acquire(blocking=False):
            self._waiting.set()
            self._lock.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self._lock.release()


def test_a_vote_racing_the_close_never_leaves_the_question_showing_open(
    votebox: VoteBox, clock: VirtualClock
) -> None:
    """The web thread reads "open, answered", the tree closes the question and its "closed"
    event goes out, then the web thread's stale "open" event lands last: every page that
    (re)connected was sent an open question the robot had moved on from. The interleaving is
    forced: the answered event is held at the hub until the tree's close either published
    (the race) or is seen waiting for the bridge's lock (the fix)."""
    hub = PausingHub()
    with make_server(hub, votebox, clock) as server:
        question = ask(votebox, clock)
        server._bridge._lock = WatchedLock(hub.overtaken)
        hub.armed = True
        votes: list[tuple[int, Any]] = []
        voter = threading.Thread(
            target=lambda: votes.append(
                Client(server).vote({"question_id": question.id, "choice": "first"})
            )
        )
        voter.start()
        assert hub.paused.wait(5), "the vote's answered event never reached the hub"
        closer = threading.Thread(target=votebox.close, args=(question.id,))
        closer.start()
        assert hub.overtaken.wait(5), "the close neither published nor waited to"
        hub.release.set()
        closer.join(5)
        voter.join(5)
        assert votes and votes[0][0] == 200
        stream = Stream(server)  # a page that connects now
        try:
            (replayed,) = stream.messages(1)
        finally:
            stream.close()
        assert replayed["kind"] == "question"
        assert replayed["data"]["open"] is False
        assert replayed["data"]["closed_id"] == question.id
