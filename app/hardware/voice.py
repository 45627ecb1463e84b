"""Speech: espeak-ng on the robot, a timed record in simulation.

The real backend does **not** speak through pyttsx3's ``runAndWait``: that call hangs on the
Raspberry Pi (pyttsx3 #126, #440), a hang inside the process cannot be interrupted, and
``save_to_file`` followed by ``say`` on one engine overwrites the file. Instead each utterance
runs two child processes, each of which can be killed:

1. ``espeak-ng -w utterance.wav`` synthesises to a WAV (the same libespeak-ng pyttsx3 would
   load, without a Python engine or an event loop to hang), killed after ``timeout_s``;
2. ``aplay`` plays the WAV, killed when it runs longer than the WAV plus a grace period (or
   ``timeout_s``).

Both run in a worker thread, so :meth:`EspeakVoice.say` returns at once and a behaviour polls
:attr:`~EspeakVoice.speaking`. With no audio device the WAV is still written (``last_wav``)
and the failure is logged once.

The simulated backend records what was said and keeps ``speaking`` true on the injected clock
for as long as espeak-ng would take to say it (:func:`speech_duration`).
"""

from __future__ import annotations

import logging
import re
import shutil
import subprocess
import tempfile
import threading
import wave
from dataclasses import dataclass, replace
from pathlib import Path

from app.clock import Clock
from app.hardware.errors import HardwareError
from app.hardware.recent import Recent

log = logging.getLogger(__name__)

#: espeak-ng's default speaking rate, words per minute.
DEFAULT_RATE_WPM = 175
#: espeak-ng's rate counts "words" of about this many letters (fitted to espeak-ng 1.51).
LETTERS_PER_WORD = 5.5
#: The pause espeak-ng makes at a comma or a full stop, at the default rate (fitted).
PUNCTUATION_PAUSE_S = 0.29
#: How long aplay may run beyond the WAV's own length before it counts as hung.
PLAY_GRACE_S = 2.0

_LETTER = re.compile(r"[^\W_]")
_PAUSE = re.compile(r"[,.;:!?]")


def speech_duration(text: str, rate_wpm: float = DEFAULT_RATE_WPM) -> float:
    """Seconds espeak-ng takes to say ``text`` at ``rate_wpm``.

    A model calibrated against espeak-ng 1.51's WAV lengths (within about 15% for sentences of
    1..26 words at 120..250 wpm): letters at ``rate_wpm`` words of 5.5 letters, plus a pause
    at each punctuation mark, both scaled by the rate.
    """
    if rate_wpm <= 0:
        raise ValueError(f"rate_wpm must be > 0, got {rate_wpm}")
    letters = len(_LETTER.findall(text))
    pauses = len(_PAUSE.findall(text))
    letters_per_s = rate_wpm * LETTERS_PER_WORD / 60.0
    return letters / letters_per_s + pauses * PUNCTUATION_PAUSE_S * DEFAULT_RATE_WPM / rate_wpm


def _check_text(text: str) -> str:
    if not isinstance(text, str):
        raise TypeError(f"say() takes a string, got {type(text).__name__}")
    stripped = text.strip()
    if not stripped:
        raise ValueError("say() needs some text to say, got an empty string")
    return stripped


def _check_settings(rate_wpm: int, volume: float, timeout_s: float) -> None:
    if not 80 <= rate_wpm <= 450:
        raise ValueError(f"rate_wpm must be in 80..450 (espeak-ng's range), got {rate_wpm}")
    if not 0.0 <= volume <= 1.0:
        raise ValueError(f"volume must be in [0, 1], got {volume}")
    if timeout_s <= 0:
        raise ValueError(f"timeout_s must be > 0, got {timeout_s}")


def wav_duration(path: str | Path) -> float:
    """Length of a PCM WAV file in seconds."""
    with wave.open(str(path), "rb") as wav:
        return wav.getnframes() / float(wav.getframerate())


# --------------------------------------------------------------------------------------------
# Simulated backend


@dataclass(frozen=True)
class Utterance:
    """One thing the simulated voice said: when, for how long, and whether it was cut off."""

    text: str
    start: float
    duration: float
    #: When it was cancelled (by :meth:`SimVoice.cancel` or a newer ``say``), else None.
    cancelled_at: float | None = None
    #: True when the time limit cut it short.
    truncated: bool = False

    @property
    def end(self) -> float:
        """When the voice fell silent."""
        natural = self.start + self.duration
        return natural if self.cancelled_at is None else min(natural, self.cancelled_at)


class SimVoice:
    """A voice that only keeps time: ``speaking`` for :func:`speech_duration` on the clock."""

    def __init__(
        self,
        clock: Clock,
        *,
        rate_wpm: int = DEFAULT_RATE_WPM,
        volume: float = 1.0,
        timeout_s: float = 20.0,
    ) -> None:
        _check_settings(rate_wpm, volume, timeout_s)
        self._clock = clock
        self.rate_wpm = rate_wpm
        self.volume = volume
        self.timeout_s = timeout_s
        #: Everything said, oldest first.
        self.said: Recent[Utterance] = Recent(20_000)

    def say(self, text: str) -> None:
        text = _check_text(text)
        self.cancel()
        natural = speech_duration(text, self.rate_wpm)
        duration = min(natural, self.timeout_s)
        now = self._clock.now()
        self.said.append(Utterance(text, now, duration, truncated=natural > self.timeout_s))
        log.debug("sim voice says %r for %.2f s", text, duration)

    @property
    def speaking(self) -> bool:
        return bool(self.said) and self._clock.now() < self.said[-1].end

    def cancel(self) -> None:
        if self.speaking:
            self.said[-1] = replace(self.said[-1], cancelled_at=self._clock.now())

    def close(self) -> None:
        self.cancel()


# --------------------------------------------------------------------------------------------
# espeak-ng backend


class _Job:
    """One utterance in flight: its text, the child process running now, and a cancel flag."""

    def __init__(self, text: str, wav: Path) -> None:
        self.text = text
        self.wav = wav
        self.proc: subprocess.Popen[bytes] | None = None
        self.cancelled = False
        self.thread: threading.Thread | None = None


class EspeakVoice:
    """Speech through the espeak-ng command and aplay, each in a killable child process.

    ``espeak``/``aplay`` are the commands to run (names on ``$PATH`` or paths); ``audio_device``
    is an ALSA device for ``aplay -D`` (None: the default device); ``wav_dir`` keeps the WAV
    files (None: a private temporary directory removed by :meth:`close`).
    """

    def __init__(
        self,
        *,
        rate_wpm: int = DEFAULT_RATE_WPM,
        volume: float = 1.0,
        name: str = "en",
        timeout_s: float = 20.0,
        audio_device: str | None = None,
        espeak: str = "espeak-ng",
        aplay: str = "aplay",
        wav_dir: str | Path | None = None,
    ) -> None:
        _check_settings(rate_wpm, volume, timeout_s)
        found = shutil.which(espeak)
        if found is None:
            raise HardwareError(
                "voice",
                f"the speech synthesiser {espeak!r} is not installed",
                "sudo apt install espeak-ng libespeak-ng1",
            )
        self._espeak = found
        self._aplay = shutil.which(aplay)
        if self._aplay is None:
            log.warning(
                "voice: %r not found: speech is written to WAV files but not played "
                "(fix: sudo apt install alsa-utils)",
                aplay,
            )
        self.rate_wpm = rate_wpm
        self.volume = volume
        self.name = name
        self.timeout_s = timeout_s
        self.audio_device = audio_device
        self._own_dir = wav_dir is None
        self._dir = Path(tempfile.mkdtemp(prefix="affecta-voice-") if wav_dir is None else wav_dir)
        self._dir.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._job: _Job | None = None
        self._count = 0
        self._warned_playback = False
        #: The WAV of the latest fully synthesised utterance (kept even with no audio device).
        self.last_wav: Path | None = None
        #: The last problem (synthesis or playback), for status displays; None when all went well.
        self.last_error: str | None = None

    # -- the interface -------------------------------------------------------------------------

    def say(self, text: str) -> None:
        text = _check_text(text)
        self.cancel()
        with self._lock:
            self._count += 1
            job = _Job(text, self._dir / f"utterance-{self._count}.wav")
            self._job = job
        job.thread = threading.Thread(
            target=self._run, args=(job,), name="espeak-voice", daemon=True
        )
        job.thread.start()

    @property
    def speaking(self) -> bool:
        job = self._job
        return job is not None and job.thread is not None and job.thread.is_alive()

    def cancel(self) -> None:
        with self._lock:
            job = self._job
            if job is None:
                return
            job.cancelled = True
            if job.proc is not None and job.proc.poll() is None:
                job.proc.kill()

    def close(self) -> None:
        self.cancel()
        job = self._job
        if job is not None and job.thread is not None:
            job.thread.join(timeout=2.0)
        if self._own_dir:
            shutil.rmtree(self._dir, ignore_errors=True)

    # -- the worker ----------------------------------------------------------------------------

    def synth_command(self, wav: Path) -> list[str]:
        """The espeak-ng command line that writes ``wav`` (text comes on stdin)."""
        return [
            self._espeak,
            "-v",
            self.name,
            "-s",
            str(self.rate_wpm),
            "-a",
            str(round(self.volume * 100)),
            "-b",
            "1",
            "-w",
            str(wav),
            "--stdin",
        ]

    def play_command(self, wav: Path) -> list[str]:
        """The aplay command line that plays ``wav``."""
        assert self._aplay is not None
        device = ["-D", self.audio_device] if self.audio_device else []
        return [self._aplay, "-q", *device, str(wav)]

    def _spawn(self, job: _Job, argv: list[str], stdin: bool) -> subprocess.Popen[bytes] | None:
        with self._lock:
            if job.cancelled:
                return None
            job.proc = subprocess.Popen(
                argv,
                stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
            )
            return job.proc

    def _finish(
        self, proc: subprocess.Popen[bytes], what: str, limit: float, text: bytes | None
    ) -> str | None:
        """Wait up to ``limit`` seconds for ``proc`` (then kill it); return a problem or None."""
        try:
            _, err = proc.communicate(text, timeout=limit)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            return f"{what} did not finish within {limit:.1f} s and was killed"
        if proc.returncode < 0:
            return "cancelled"
        if proc.returncode != 0:
            lines = err.decode("utf-8", "replace").strip().splitlines()
            detail = lines[-1] if lines else f"exit status {proc.returncode}"
            return f"{what} failed: {detail}"
        return None

    def _run(self, job: _Job) -> None:
        proc = self._spawn(job, self.synth_command(job.wav), stdin=True)
        if proc is None:
            return
        problem = self._finish(proc, "espeak-ng", self.timeout_s, job.text.encode("utf-8"))
        if problem == "cancelled" or job.cancelled:
            return
        if problem is not None:
            self.last_error = problem
            log.error("voice: %s (text %r)", problem, job.text)
            return
        previous, self.last_wav = self.last_wav, job.wav
        if previous is not None and previous != job.wav:
            previous.unlink(missing_ok=True)
        if self._aplay is None:
            return
        limit = min(self.timeout_s, wav_duration(job.wav) + PLAY_GRACE_S)
        proc = self._spawn(job, self.play_command(job.wav), stdin=False)
        if proc is None:
            return
        problem = self._finish(proc, "aplay", limit, None)
        if problem is None or problem == "cancelled" or job.cancelled:
            self.last_error = None if problem is None else self.last_error
            return
        self.last_error = problem
        if not self._warned_playback:
            self._warned_playback = True
            log.warning(
                "voice: %s; speech is still written to %s (fix: check the speaker with "
                "`aplay -l` and set voice.audio_device, and that the user is in group audio)",
                problem,
                job.wav,
            )
        else:
            log.debug("voice: %s", problem)
