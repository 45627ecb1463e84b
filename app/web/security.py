"""Who may vote: the pairing token, the wrong-token limit, and the checks every request passes.

On the robot's own machine (the default 127.0.0.1) anyone who can open the page is already at
the robot. Served on the network, a passer-by on the Wi-Fi could vote, so votes then need the
pairing token the robot shows and speaks: six digits are easy to say and type, and the limits
on wrong tokens (:class:`TokenGate`) make guessing them hopeless. A limit per address alone
is not enough, since a device can take as many addresses as it likes (any of its IPv6 /64, or
a new IPv4 one per guess): the network as a whole may send :data:`NETWORK_WRONG_TOKENS` wrong
tokens in :data:`NETWORK_WINDOW_S`, and reaching that stops every token try from the network
for :data:`WRONG_TOKEN_PAUSE_S`. Either way that is at most 20 guesses per five minutes, four
a minute: searching the million codes takes about 174 days (87 on average), for a code that
changes every run; an eight-hour session gives a guesser about a 0.2 % chance.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import secrets
import threading
from collections import deque
from dataclasses import dataclass

from app.clock import Clock

log = logging.getLogger(__name__)

#: Wrong pairing tokens all other machines together may send within :data:`NETWORK_WINDOW_S`;
#: the last of them starts a pause (:data:`WRONG_TOKEN_PAUSE_S`). People mistype now and then,
#: and a tab kept from the robot's last run sends its old code once; twenty is a guesser.
NETWORK_WRONG_TOKENS = 20
#: The span (real seconds) the network's wrong tokens are counted over. Five minutes, not one:
#: a guesser that keeps under the limit gets 19 tries per span, so the span sets the rate.
NETWORK_WINDOW_S = 300.0
#: How long (real seconds) no token is tried from the network once it reached its limit: a
#: guesser that sends its twenty at once waits as long as one that spreads them. This machine
#: and the named faces, which are handed the code anyway, vote on meanwhile, so the robot's
#: own screen is never locked out.
WRONG_TOKEN_PAUSE_S = 300.0
#: Prefix length an IPv6 client is counted by: a network gets a /64 and its devices pick any
#: address in it (privacy addresses change daily), so one guesser has 2**64 of them.
IPV6_CLIENT_PREFIX = 64


def client_key(address: str) -> str:
    """The address per-client limits count: an IPv4 client of a dual-stack ("::") socket, which
    it writes as ``::ffff:a.b.c.d``, counts as ``a.b.c.d`` (and an IPv6 zone is dropped)."""
    try:
        ip = ipaddress.ip_address(address.split("%", 1)[0])
    except ValueError:
        return address
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        return str(ip.ipv4_mapped)
    return str(ip)


def guesser_key(address: str) -> str:
    """The name a client's wrong tokens are counted under: its :func:`client_key`, widened
    to its /64 for IPv6 (one device may use any address of its network's prefix)."""
    key = client_key(address)
    try:
        ip = ipaddress.ip_address(key)
    except ValueError:
        return key
    if isinstance(ip, ipaddress.IPv6Address):
        return str(ipaddress.IPv6Network((ip, IPV6_CLIENT_PREFIX), strict=False))
    return key


#: The header a client may carry the token in (or the ``token`` field of the vote's JSON).
TOKEN_HEADER = "X-Affecta-Token"

#: Every response carries these: nothing loads from elsewhere, no inline script or style runs,
#: no other site can frame the page, and the browser never guesses a content type.
SECURITY_HEADERS: tuple[tuple[str, str], ...] = (
    (
        "Content-Security-Policy",
        "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'; "
        "base-uri 'none'; form-action 'self'",
    ),
    ("X-Content-Type-Options", "nosniff"),
    ("X-Frame-Options", "DENY"),
    ("Referrer-Policy", "no-referrer"),
    ("Cross-Origin-Resource-Policy", "same-origin"),
)


def new_pairing_token() -> str:
    """A fresh 6-digit pairing token (leading zeros kept), from the OS's secure randomness."""
    return f"{secrets.randbelow(10**6):06d}"


class HttpError(Exception):
    """A refused request: the status and the message the client is shown."""

    def __init__(self, status: int, message: str, *, headers: tuple[tuple[str, str], ...] = ()):
        super().__init__(message)
        self.status = status
        self.message = message
        self.headers = headers


@dataclass
class _Failures:
    times: deque[float]


class TokenGate:
    """Checks the pairing token and limits wrong guesses, per client and over the network.

    ``token`` None means no token is needed. Times come from ``clock`` so tests need not wait.
    A client may send ``attempts_per_min`` wrong tokens a minute (then 429 for it); clients
    that are not ``local`` (this machine, a named face: they are handed the code) share
    ``network_attempts`` per ``network_window_s``, after which every token try from them is
    refused (429) for ``pause_s``. A client's wrong tokens are kept for a minute, and fewer
    than ``network_attempts`` come from the network in that time, so a scan of addresses
    costs no memory and pushes no one's record out.
    """

    WINDOW_S = 60.0

    def __init__(
        self,
        token: str | None,
        *,
        clock: Clock,
        attempts_per_min: int,
        network_attempts: int = NETWORK_WRONG_TOKENS,
        network_window_s: float = NETWORK_WINDOW_S,
        pause_s: float = WRONG_TOKEN_PAUSE_S,
    ) -> None:
        if attempts_per_min < 1:
            raise ValueError(f"attempts_per_min must be >= 1, got {attempts_per_min}")
        if network_attempts < 1:
            raise ValueError(f"network_attempts must be >= 1, got {network_attempts}")
        if network_window_s <= 0:
            raise ValueError(f"network_window_s must be > 0, got {network_window_s}")
        if pause_s < 0:
            raise ValueError(f"pause_s must be >= 0, got {pause_s}")
        self.token = token
        self._clock = clock
        self._limit = attempts_per_min
        self._network_limit = network_attempts
        self._network_window_s = network_window_s
        self._pause_s = pause_s
        self._failures: dict[str, _Failures] = {}
        self._network: deque[float] = deque()  # times of the network's wrong tokens
        self._paused_until: float | None = None
        self._lock = threading.Lock()

    @property
    def required(self) -> bool:
        return self.token is not None

    def check(self, client: str, offered: str | None, *, local: bool = False) -> None:
        """Raise :class:`HttpError` 401 (no token), 403 (wrong) or 429 (too many wrong).

        ``local``: the request comes from this machine or a named face, which the network's
        pause does not stop (they can read the code from ``/api/state`` anyway).
        """
        if self.token is None:
            return
        key = guesser_key(client)
        now = self._clock.now()
        with self._lock:
            if not local and self._paused_until is not None:
                if now < self._paused_until:
                    wait = max(1, round(self._paused_until - now))
                    raise HttpError(
                        429,
                        "too many wrong pairing tokens from the network; votes from other "
                        f"devices are paused, try again in {wait} s",
                        headers=(("Retry-After", str(wait)),),
                    )
                self._paused_until = None
                log.info("votes from the network take pairing tokens again")
            record = self._failures.get(key)
            if record is not None:
                _forget_before(record.times, now - self.WINDOW_S)
                if len(record.times) >= self._limit:
                    wait = max(1, round(self.WINDOW_S - (now - record.times[0])))
                    raise HttpError(
                        429,
                        f"too many wrong pairing tokens from this device; try again in {wait} s",
                        headers=(("Retry-After", str(wait)),),
                    )
        if offered is None or offered == "":
            raise HttpError(
                401, "this robot needs its pairing token to vote: enter the code it shows"
            )
        # surrogatepass: a JSON "\ud800" is a wrong token, not an encoding crash
        if not hmac.compare_digest(
            offered.encode("utf-8", "surrogatepass"), self.token.encode("utf-8")
        ):
            with self._lock:
                self._wrong(key, now, local=local)
            raise HttpError(403, "wrong pairing token: check the code the robot shows")
        with self._lock:
            self._failures.pop(key, None)

    def _wrong(self, key: str, now: float, *, local: bool) -> None:
        """Count a wrong token (under the lock); start the network's pause at its limit."""
        since = now - self.WINDOW_S
        # The records are kept in the order of their latest wrong token (a record moves to the
        # end when it gets one), so the expired ones are at the front.
        record = self._failures.pop(key, None)
        if record is None:
            record = _Failures(deque())
        record.times.append(now)
        self._failures[key] = record
        while True:  # (ends at the latest: the record just appended to is not expired)
            name, oldest = next(iter(self._failures.items()))
            if oldest.times[-1] > since:
                break
            del self._failures[name]
        if local:
            return
        self._network.append(now)
        _forget_before(self._network, now - self._network_window_s)
        if len(self._network) >= self._network_limit:
            self._paused_until = now + self._pause_s
            self._network.clear()
            log.warning(
                "%d wrong pairing tokens from the network within %.0f s: someone may be "
                "guessing the code; votes from other devices are paused for %.0f s",
                self._network_limit,
                self._network_window_s,
                self._pause_s,
            )


def _forget_before(times: deque[float], since: float) -> None:
    """Drop the times at or before ``since`` from the front of ``times`` (oldest first)."""
    while times and times[0] <= since:
        times.popleft()


def allowed_hosts(host: str, port: int) -> frozenset[str]:
    """Host header values a loopback server answers (guards against DNS rebinding)."""
    names = {"127.0.0.1", "localhost", "[::1]", host if ":" not in host else f"[{host}]"}
    with_port = {f"{name}:{port}" for name in names}
    # A browser leaves the port out of Host only for the scheme's default port.
    return frozenset(with_port | names if port == 80 else with_port)
