"""The web server against clients that misbehave on purpose or by accident: malformed ids and
request lines, bodies that never arrive, slow and idle connections by the hundred, token
guessers that rotate their addresses, and a vote that races the tree closing its question.

Real sockets against a real :class:`~app.web.WebServer` on this machine; limits are lowered
through :class:`~app.web.server.ServerLimits` so no test needs a thousand sockets. Waits are
bounded (socket timeouts, joins), never asserted on.
"""

from __future__ import annotations

import http.client
import json
import logging
import socket
import threading
from typing import Any

import pytest
from test_web_server import Client, Stream, ask, make_server, wait_until

from app.clock import VirtualClock
from app.events import Event, EventHub
from app.votes import VoteBox
from app.web import WebServer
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
    """Everything the server sends until it closes the connection; AssertionError when it
    has neither closed nor finished within the socket's timeout."""
    chunks = []
    try:
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    except ConnectionResetError:  # (closed with our unread bytes: what came before counts)
        pass
    except TimeoutError:
        raise AssertionError(f"the server kept the connection open; it sent {chunks}") from None
    return b"".join(chunks)


def connect(server: WebServer, source: str = "127.0.0.1") -> socket.socket:
    return socket.create_connection(
        ("127.0.0.1", server.port), timeout=5, source_address=(source, 0)
    )


def get_face(sock: socket.socket, port: int) -> tuple[int, bytes]:
    """GET /face on ``sock``: the status and the raw reply."""
    sock.sendall(b"GET /face HTTP/1.1\r\nHost: 127.0.0.1:%d\r\nConnection: close\r\n\r\n" % port)
    reply = read_reply(sock)
    assert reply.startswith(b"HTTP/1."), f"no HTTP reply, got {reply[:80]!r}"
    return int(reply.split()[1]), reply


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


# ---- slow, idle and too many connections -----------------------------------------------------


def deadline_server(hub: EventHub, votebox: VoteBox, clock: VirtualClock, seconds: float) -> Any:
    from app.web.server import ServerLimits

    return make_server(hub, votebox, clock, limits=ServerLimits(request_deadline_s=seconds))


def test_a_request_trickled_in_line_by_line_is_answered_408_at_its_deadline(
    hub: EventHub, votebox: VoteBox, clock: VirtualClock
) -> None:
    """The socket timeout is per read: a header line every few seconds held the connection,
    and its thread, for ever. The whole request now has a deadline (here 0.5 s)."""
    import select

    with deadline_server(hub, votebox, clock, 0.5) as server:
        with connect(server) as sock:
            sock.sendall(b"GET /face HTTP/1.1\r\nHost: 127.0.0.1:%d\r\n" % server.port)
            for _ in range(60):  # a line every 0.05 s, up to 3 s, until the server answers
                if select.select([sock], [], [], 0.05)[0]:
                    break
                try:
                    sock.sendall(b"X-Slow: yes\r\n")
                except OSError:
                    break
            status, data = status_and_json(read_reply(sock))
        assert status == 408 and "did not arrive" in data["error"]
        wait_until("the connection to be freed", lambda: server.connection_count == 0)


def test_a_vote_whose_body_never_comes_is_answered_408(
    hub: EventHub, votebox: VoteBox, clock: VirtualClock
) -> None:
    """A body shorter than its Content-Length, the client waiting: it hung for the socket
    timeout (10 s) and was closed with no answer."""
    with deadline_server(hub, votebox, clock, 0.5) as server:
        question = ask(votebox, clock)
        with connect(server) as sock:
            sock.sendall(
                b"POST /api/vote HTTP/1.1\r\nHost: 127.0.0.1:%d\r\n"
                b'Content-Type: application/json\r\nContent-Length: 100\r\n\r\n{"question_id"'
                % server.port
            )
            status, data = status_and_json(read_reply(sock))
        assert status == 408 and "did not arrive" in data["error"]
        assert votebox.answer_for(question.id) is None


def test_a_connection_that_sends_nothing_is_closed_at_the_deadline(
    hub: EventHub, votebox: VoteBox, clock: VirtualClock
) -> None:
    """Idle connections (opened and left) are closed without a word, as an idle kept-alive
    one is, and their slots are free again."""
    with deadline_server(hub, votebox, clock, 0.5) as server:
        socks = [connect(server) for _ in range(3)]
        try:
            for sock in socks:
                assert read_reply(sock) == b""
        finally:
            for sock in socks:
                sock.close()
        wait_until("the connections to be freed", lambda: server.connection_count == 0)


def test_one_device_cannot_hold_more_than_its_share_of_connections(
    hub: EventHub, votebox: VoteBox, clock: VirtualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One device could hold any number of idle connections, each a file descriptor and a
    thread, until the process had none left (every page dead, the local face too). Past its
    share it is now refused at once, with a JSON 429; the robot's own screen still gets in."""
    from app.web.server import ServerLimits

    limits = ServerLimits(
        max_connections=8, max_connections_per_client=3, local_connection_reserve=3
    )
    with make_server(hub, votebox, clock, limits=limits) as server:
        as_other_devices(server, monkeypatch)
        held = [connect(server, "127.0.0.2") for _ in range(3)]
        try:
            with connect(server, "127.0.0.2") as sock:
                status, reply = get_face(sock, server.port)
            assert status == 429, reply
            head, _, body = reply.partition(b"\r\n\r\n")
            assert b"Retry-After: 5" in head and b"Content-Security-Policy" in head
            assert "connections open" in json.loads(body)["error"]
            with connect(server, "127.0.0.3") as sock:  # another device is served
                assert get_face(sock, server.port)[0] == 200
            with connect(server) as sock:  # and so is the robot's own face
                assert get_face(sock, server.port)[0] == 200
        finally:
            for sock in held:
                sock.close()
        wait_until("the device's connections to be freed", lambda: server.connection_count == 0)
        with connect(server, "127.0.0.2") as sock:
            assert get_face(sock, server.port)[0] == 200


def test_devices_together_leave_the_robots_own_face_its_reserve(
    hub: EventHub, votebox: VoteBox, clock: VirtualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Other machines together get all connections but the local reserve (then 503); the
    robot's face gets in until every connection is taken, and the server never holds more."""
    from app.web.server import ServerLimits

    limits = ServerLimits(
        max_connections=8, max_connections_per_client=2, local_connection_reserve=3
    )
    with make_server(hub, votebox, clock, limits=limits) as server:
        as_other_devices(server, monkeypatch)
        held = [connect(server, f"127.0.0.{2 + n // 2}") for n in range(5)]
        try:
            with connect(server, "127.0.0.9") as sock:
                status, reply = get_face(sock, server.port)
            assert status == 503 and b"too many devices" in reply
            held += [connect(server) for _ in range(2)]  # the robot's face: 7 of 8
            with connect(server) as sock:
                assert get_face(sock, server.port)[0] == 200
            wait_until("that page's connection to be freed", lambda: server.connection_count == 7)
            held.append(connect(server))
            wait_until("8 connections", lambda: server.connection_count == 8)
            with connect(server) as sock:
                status, reply = get_face(sock, server.port)
            assert status == 503 and b"too many connections" in reply
            assert server.connection_count == 8
        finally:
            for sock in held:
                sock.close()
        wait_until("the connections to be freed", lambda: server.connection_count == 0)


def test_out_of_descriptors_the_accept_loop_waits_instead_of_spinning(
    hub: EventHub, votebox: VoteBox, clock: VirtualClock, caplog: pytest.LogCaptureFixture
) -> None:
    """accept() failing with EMFILE leaves the connection queued and the listening socket
    readable: the loop retried at once, at full CPU, for as long as the descriptors ran out.
    Now each failure waits ACCEPT_BACKOFF_S first (and says so once)."""
    import errno

    from app.web import server as web

    class Exhausted:
        def accept(self) -> Any:
            raise OSError(errno.EMFILE, "Too many open files")

    class Waits(threading.Event):
        def __init__(self) -> None:
            super().__init__()
            self.waited: list[float | None] = []

        def wait(self, timeout: float | None = None) -> bool:
            self.waited.append(timeout)
            return False

    app = make_server(hub, votebox, clock)  # (not started: its accept loop is driven here)
    app._stopping = waits = Waits()
    httpd = web._HTTPServer(("127.0.0.1", 0), web._Handler, app, socket.AF_INET)
    listening = httpd.socket
    try:
        httpd.socket = Exhausted()
        caplog.set_level(logging.WARNING, logger="app.web.server")
        for _ in range(3):
            httpd._handle_request_noblock()  # what the loop does when the socket is readable
    finally:
        httpd.socket = listening
        httpd.server_close()
    assert len(waits.waited) == 3 and set(waits.waited) == {web.ACCEPT_BACKOFF_S}
    assert len([r for r in caplog.records if "cannot accept" in r.getMessage()]) == 1


FULL_SERVER = """
import os, resource, sys
resource.setrlimit(resource.RLIMIT_NOFILE, (1024, 4096))  # a systemd service's soft limit
from app.clock import MonotonicClock
from app.config import WebConfig
from app.events import EventHub
from app.votes import VoteBox
from app.web import WebServer
server = WebServer(EventHub(), VoteBox(), config=WebConfig(port=0), clock=MonotonicClock())
server.start()
print(server.port, flush=True)
for line in sys.stdin:
    with open(os.devnull, "rb"):  # a file the robot needs (its serial port, after a drop)
        pass
    print(server.connection_count, len(os.listdir("/proc/self/fd")),
          resource.getrlimit(resource.RLIMIT_NOFILE)[0], flush=True)
"""


def test_the_default_limits_keep_a_full_server_under_1024_descriptors() -> None:
    """With its default limits and a full house of idle connections, the server holds well
    under a systemd service's 1024 descriptors (APP_FILES left for the robot's own files),
    refuses more with a JSON 503 instead of failing accept(), and can still open a file; its
    start raised the soft limit to the hard one as well."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from app.web.server import APP_FILES, MAX_CONNECTIONS

    if not Path("/proc/self/fd").is_dir():
        pytest.skip("needs /proc to count descriptors")
    assert MAX_CONNECTIONS + APP_FILES <= 1024
    root = Path(__file__).resolve().parent.parent
    env = {**os.environ, "PYTHONPATH": str(root)}
    child = subprocess.Popen(
        [sys.executable, "-c", FULL_SERVER],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        cwd=root,
    )
    assert child.stdin is not None and child.stdout is not None
    held: list[socket.socket] = []

    def ask_child() -> tuple[int, int, int]:
        child.stdin.write("?\n")  # type: ignore[union-attr]
        child.stdin.flush()  # type: ignore[union-attr]
        count, fds, soft = child.stdout.readline().split()  # type: ignore[union-attr]
        return int(count), int(fds), int(soft)

    try:
        port = int(child.stdout.readline())
        for _ in range(MAX_CONNECTIONS):
            held.append(socket.create_connection(("127.0.0.1", port), timeout=5))
        for _ in range(10):  # one more than the limit, ten times
            with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
                sock.sendall(b"GET /face HTTP/1.1\r\nHost: 127.0.0.1:%d\r\n\r\n" % port)
                status, data = status_and_json(read_reply(sock))
            assert status == 503 and "too many connections" in data["error"]
        count, fds, soft = ask_child()  # (the refusals above came after every one was counted)
        assert count == MAX_CONNECTIONS
        assert fds <= 1024 - APP_FILES, f"{fds} descriptors open with the server full"
        assert soft == 4096
    finally:
        for sock in held:
            sock.close()
        child.kill()
        child.wait(10)


# ---- guessing the pairing code from many addresses -----------------------------------------


def vote_from(server: WebServer, source: str, question_id: str, token: str) -> tuple[int, Any]:
    """A vote sent from ``source`` (any 127.x.y.z is this machine's to connect from)."""
    conn = http.client.HTTPConnection(
        "127.0.0.1", server.port, timeout=5, source_address=(source, 0)
    )
    try:
        body = json.dumps({"question_id": question_id, "choice": "first", "token": token})
        conn.request("POST", "/api/vote", body, {"Content-Type": "application/json"})
        response = conn.getresponse()
        return response.status, json.loads(response.read())
    finally:
        conn.close()


def as_other_devices(server: WebServer, monkeypatch: pytest.MonkeyPatch) -> None:
    """Make every loopback address but 127.0.0.1 count as another machine on the network, so
    one test can be a crowd of devices (or one device with many addresses)."""
    monkeypatch.setattr(server, "is_local_client", lambda address: address == "127.0.0.1")


def test_rotating_addresses_does_not_buy_more_guesses_at_the_code(
    hub: EventHub,
    votebox: VoteBox,
    clock: VirtualClock,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """The wrong-token limit was per address only: a new address per guess was never slowed
    (the review's 298 loopback aliases got 298 plain 403s in half a second). Past the
    network's budget every token try from another device is refused, even the right one,
    until the pause ends; the robot's own screen votes on."""
    from app.web.server import ServerLimits

    real = VirtualClock()  # the limits count real time
    with make_server(
        hub,
        votebox,
        clock,
        require_token=True,
        token="424242",
        token_attempts_per_min=3,
        gate_clock=real,
        limits=ServerLimits(network_wrong_tokens=5, wrong_token_pause_s=300.0),
    ) as server:
        as_other_devices(server, monkeypatch)
        question = ask(votebox, clock, timeout_s=10_000)
        caplog.set_level(logging.WARNING, logger="app.web.security")
        for n in range(1, 6):  # five devices, one wrong guess each: under every per-device limit
            status, data = vote_from(server, f"127.0.1.{n}", question.id, f"00000{n}")
            assert status == 403, data
        status, data = vote_from(server, "127.0.1.6", question.id, "424242")
        assert status == 429 and "from the network" in data["error"]
        for n in range(7, 10):
            assert vote_from(server, f"127.0.1.{n}", question.id, "424242")[0] == 429
        assert votebox.answer_for(question.id) is None
        paused = [r for r in caplog.records if "paused" in r.getMessage()]
        assert len(paused) == 1  # said once, not once per refused try
        # The robot's own screen is handed the code and votes on.
        assert vote_from(server, "127.0.0.1", question.id, "424242")[0] == 200
        question = ask(votebox, clock, timeout_s=10_000)
        clock.advance(1000)  # the robot's clock (a fast simulation) does not end the pause
        real.advance(299)
        assert vote_from(server, "127.0.1.10", question.id, "424242")[0] == 429
        real.advance(2)
        assert vote_from(server, "127.0.1.10", question.id, "424242")[0] == 200


def test_an_ipv6_device_is_counted_by_its_64_and_ipv4_as_itself() -> None:
    """A device picks any address in its network's /64 (privacy addresses), so per-device
    wrong tokens are counted per /64; an IPv4 client of a dual-stack socket is itself."""
    from app.web.security import guesser_key

    assert guesser_key("2001:db8:1:2::1") == guesser_key("2001:db8:1:2:ffff:1:2:3")
    assert guesser_key("2001:db8:1:2::1") == "2001:db8:1:2::/64"
    assert guesser_key("2001:db8:1:2::1") != guesser_key("2001:db8:1:3::1")
    assert guesser_key("fe80::1%eth0") == guesser_key("fe80::2")
    assert guesser_key("::ffff:192.0.2.7") == guesser_key("192.0.2.7") == "192.0.2.7"
    assert guesser_key("192.0.2.7") != guesser_key("192.0.2.8")


def test_a_scan_of_addresses_neither_pushes_a_guessers_record_out_nor_fills_memory() -> None:
    """The record of wrong tokens was capped at 10,000 addresses, oldest first: a scan of
    addresses pushed a guesser's own record out, and its per-device limit with it, while
    filling the cap. Now the network's pause stops the scan after a few wrong tokens, and
    only those are kept."""
    from app.web.security import HttpError, TokenGate

    real = VirtualClock()
    gate = TokenGate("424242", clock=real, attempts_per_min=2)
    for guess in ("000000", "000001"):
        with pytest.raises(HttpError):
            gate.check("192.0.2.1", guess)
    for n in range(10_001):  # a scan of addresses, a wrong token from each
        with pytest.raises(HttpError):
            gate.check(f"10.0.{n // 256}.{n % 256}", "999999")
        real.advance(0.001)
    with pytest.raises(HttpError) as refused:
        gate.check("192.0.2.1", "424242")
    assert refused.value.status == 429
    assert len(gate._failures) <= 21  # the network's 20 wrong tokens and the guesser's


def test_a_guesser_gets_about_four_tries_a_minute_however_it_paces_them() -> None:
    """The rate docs/web.md states (about 174 days to try every code): a guesser sending
    from a new address every half second of real time, for an hour, has at most twenty
    guesses checked per five minutes; without the network's limit it had all 7,200."""
    from app.web.security import HttpError, TokenGate

    real = VirtualClock()
    gate = TokenGate("424242", clock=real, attempts_per_min=10)
    checked = 0
    for n in range(7200):
        try:
            gate.check(f"10.1.{n // 256}.{n % 256}", "999999")
        except HttpError as refused:
            checked += refused.status == 403  # (429: refused without a look at the token)
        real.advance(0.5)
    assert checked <= 20 * 12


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
