"""A dead man's switch for the real robot: a small process that stops the Create 2 when the
app's process dies without closing the driver.

The driver stops the wheels on every way out the app sees (an exception, SIGINT, SIGTERM,
``atexit``). A SIGKILL, the systemd watchdog's abort or a crash inside C code leaves it no
chance, and the Open Interface has no timeout: the robot keeps its last drive command. Under
systemd the unit's ``ExecStopPost=`` (``affecta stop-base``) catches that; a robot run by hand
has this guard.

:class:`StopGuard` starts a child Python process (``python -I -c``, importing pyserial and
nothing of the app, so it costs milliseconds and a few MB) with a pipe to it. The child
blocks reading that pipe. A clean close writes ``bye`` and the child exits without a byte to
the robot. When the app's process dies in any way, the kernel closes the pipe's other end,
the child reads end-of-file instead, opens the serial port and sends
:func:`~app.emergency_stop.stop_sequence`. The child ignores SIGINT and SIGTERM and runs in
its own session, so Ctrl-C in the terminal or a signal to the process group cannot take it
down before the app it guards.

It also watches an app that is still there but has stopped ticking (suspended by SIGSTOP or
a debugger, or hung in C code): the app's loop writes a beat (``.``) as it ticks
(:meth:`StopGuard.beat`, through the driver's :meth:`~app.hardware.roomba.Roomba.alive`), and
when beats stop coming for ``hang_s`` the child sends
:func:`~app.emergency_stop.halt_sequence`: the wheels to zero and nothing else. A loop that
comes back finds the robot standing; the driver sees the wheels differ from the command in
force and sends it again. Under systemd the watchdog restarts such a service too, but only
after ``WatchdogSec``.
"""

from __future__ import annotations

import logging
import math
import os
import subprocess
import sys
import threading
import time
import weakref

log = logging.getLogger(__name__)

#: What the guard process runs (argv: url, baud rate, "1" to hold RTS low, the stop as hex).
#: It imports pyserial and opens the port *before* it says "armed", so a guard that could
#: not stop anything never reports itself armed, and once the app is gone only a write is
#: left to do (about a millisecond: under systemd, the rest of the service's processes are
#: killed as soon as its main process has died). A write that fails on the open port (the
#: adapter was unplugged and came back) is tried once more on a freshly opened one.
GUARD_PROGRAM = r"""
import os, select, signal, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
url, baudrate, hold_rts = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "1"
stop, halt = bytes.fromhex(sys.argv[4]), bytes.fromhex(sys.argv[5])
hang_s = float(sys.argv[6])

def opened():
    port = serial.serial_for_url(
        url, do_not_open=True, baudrate=baudrate, timeout=0, write_timeout=1.0
    )
    if hold_rts:
        port.rts = False
    port.open()
    return port

try:
    import serial
    port = opened()
except Exception as exc:
    sys.stdout.write(f"cannot open {url}: {exc}\n")
    sys.exit(1)
try:
    sys.stdout.write("armed\n")
    sys.stdout.flush()
except OSError:  # the app died before it read this: send the stop anyway (one is never wrong)
    os.dup2(os.open(os.devnull, os.O_WRONLY), 1)  # (and no "Exception ignored" at exit)
# The app's words are "bye" and "stop", then it closes the pipe; while its loop runs it
# writes a "." each tick. Beats that stop coming (it is suspended, or hung) while the
# process lives on: the wheels are stopped, once, and nothing else (the stream and the
# mode stay, so a loop that comes back finds the robot as it left it, but standing).
fd = sys.stdin.fileno()
said, beating, halted = b"", False, False
while True:
    ready, _, _ = select.select([fd], [], [], hang_s if beating and not halted else None)
    if not ready:
        try:
            port.write(halt)
            port.flush()
            print(
                f"affecta stop guard: the app's loop has not ticked for {hang_s:g} s "
                f"(suspended or hung); wheels stopped on {url}",
                file=sys.stderr,
            )
        except Exception as exc:
            print(f"affecta stop guard: could not stop the wheels on {url}: {exc}", file=sys.stderr)
        halted = True
        continue
    chunk = os.read(fd, 4096)
    if not chunk:
        break
    if b"." in chunk:
        beating, halted = True, False
    said = (said + chunk.replace(b".", b""))[-8:]
word = said
if word == b"bye":
    sys.exit(0)
why = "the app could not stop the robot itself" if word == b"stop" else "the app died"
for attempt in (1, 2):
    try:
        if attempt == 2:
            port = opened()
        port.write(stop)
        port.flush()
        break
    except Exception as exc:
        problem = exc
        try:
            port.close()
        except Exception:
            pass
else:
    print(
        f"affecta stop guard: {why}; the robot on {url} could not be stopped: {problem}",
        file=sys.stderr,
    )
    sys.exit(1)
print(f"affecta stop guard: {why}; stop sent to the robot on {url}", file=sys.stderr)
"""

#: Seconds to wait for the guard process to say it is armed (a Pi starts Python in ~0.2 s).
ARM_TIMEOUT_S = 10.0
#: Default seconds without a beat (the app's loop not ticking) before the guard stops the
#: wheels: ten ticks of 100 ms; ``[robot] stop_guard_hang_s``.
HANG_S = 1.0
#: Beats are written at most this often (a tick is 100 ms; a write per tick is not needed).
BEAT_EVERY_S = 0.2


#: The guards armed in this process (see :func:`_after_fork_in_child`).
_ARMED: weakref.WeakSet[StopGuard] = weakref.WeakSet()


def _after_fork_in_child() -> None:
    """A child forked without exec must not hold a guard's pipe: the guard would wait for the
    child too, and not fire when the app dies. Its copy is closed (the app's stays open)."""
    for guard in list(_ARMED):
        process, guard.process = guard.process, None
        if process is not None and process.stdin is not None:
            process.stdin.close()


os.register_at_fork(after_in_child=_after_fork_in_child)


class StopGuard:
    """Arms a guard process for the robot on ``url``; :meth:`release` disarms it."""

    def __init__(
        self, url: str, baudrate: int, *, brc_wake: bool = False, hang_s: float = HANG_S
    ) -> None:
        if not hang_s > 0:
            raise ValueError(f"hang_s must be > 0, got {hang_s!r}")
        self.url = url
        self.baudrate = baudrate
        self.brc_wake = brc_wake
        self.hang_s = hang_s
        self.process: subprocess.Popen[bytes] | None = None
        self._beat_at = -math.inf  # (monotonic time of the last beat written)
        #: Why the last :meth:`arm` did not arm (None once it did).
        self.problem: str | None = None

    @property
    def armed(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def arm(self) -> bool:
        """Start the guard process; whether it is armed. A guard that cannot start is logged
        as a warning (the robot runs unguarded against SIGKILL), never an error."""
        from app.emergency_stop import halt_sequence, raw_port, stop_sequence

        if self.armed:
            return True
        argv = [
            sys.executable,
            "-I",
            "-c",
            GUARD_PROGRAM,
            raw_port(self.url),
            str(self.baudrate),
            "1" if self.brc_wake else "0",
            stop_sequence().hex(),
            halt_sequence().hex(),
            repr(self.hang_s),
        ]
        try:
            process = subprocess.Popen(
                argv,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                start_new_session=True,  # not in the terminal's process group: Ctrl-C is ours
            )
        except OSError as exc:
            return self._not_armed(f"not started ({exc})")
        ready = _readline_within(process, ARM_TIMEOUT_S)
        if ready != b"armed\n":
            process.kill()
            process.wait()
            why = ready.decode(errors="replace").strip() or "no answer"
            return self._not_armed(f"did not arm ({why})")
        self.process = process
        self.problem = None
        _ARMED.add(self)
        log.debug("stop guard armed for %s (pid %d)", self.url, process.pid)
        return True

    def beat(self) -> None:
        """The app's loop is ticking: called every tick, written at most every
        :data:`BEAT_EVERY_S`. When beats stop coming for ``hang_s`` while the process lives on
        (Ctrl-Z is handled before it suspends; SIGSTOP, a debugger or a hang are not), the
        guard stops the wheels. Beats start the watch: before the first, nothing is timed."""
        process = self.process
        now = time.monotonic()
        if process is None or process.stdin is None or now - self._beat_at < BEAT_EVERY_S:
            return
        self._beat_at = now
        try:
            process.stdin.write(b".")
            process.stdin.flush()
        except (OSError, ValueError):  # the guard is gone; release() says so
            pass

    def _not_armed(self, problem: str) -> bool:
        self.problem = (
            f"stop guard for {self.url} {problem}: a SIGKILL would leave the robot driving"
        )
        log.warning("%s", self.problem)
        return False

    def release(self, *, stopped: bool = True, timeout_s: float = 2.0) -> bool:
        """Disarm. ``stopped``: the caller has stopped the robot itself, and the guard exits
        without a byte to it; else (the driver's own stop could not be written) the guard
        sends its stop now, on a port of its own. Whether the robot is known stopped: the
        caller's word, or the guard's stop written (False when it could not be, or no guard
        was armed to send it). Idempotent."""
        process, self.process = self.process, None
        _ARMED.discard(self)
        if process is None:
            return stopped
        assert process.stdin is not None
        try:
            process.stdin.write(b"bye" if stopped else b"stop")
            process.stdin.close()
        except OSError:  # it is gone already
            pass
        try:
            code = process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            code = process.wait()
        if process.stdout is not None:
            process.stdout.close()
        return stopped or code == 0


def _readline_within(process: subprocess.Popen[bytes], timeout_s: float) -> bytes:
    """The child's first line of output, or b"" if none came within ``timeout_s``."""
    stdout = process.stdout
    assert stdout is not None
    out: list[bytes] = []
    reader = threading.Thread(target=lambda: out.append(stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    return out[0] if out else b""


__all__ = ["ARM_TIMEOUT_S", "BEAT_EVERY_S", "GUARD_PROGRAM", "HANG_S", "StopGuard"]
