"""Where a report goes: a directory this process can write, checked before the work starts.

An ``--out`` that is a file, sits under a file, or may not be written would otherwise be found
out only when the first figure is saved, after minutes of simulation (or, in a repeat, after
each worker's protocol run, whose work is then lost).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

from app.store import make_directory  # (a symlink loop's real reason, not "File exists")

log = logging.getLogger(__name__)


def output_dir(out: str | Path) -> Path:
    """``out``, made with its parents if missing, shown to be a writable directory.

    Raises ValueError saying what is wrong with it.
    """
    out = Path(out)
    try:
        make_directory(out)
    except FileExistsError:
        raise ValueError(f"{out}: exists and is not a directory") from None
    except OSError as exc:
        raise ValueError(f"{out}: cannot make it ({exc.strerror or exc})") from None
    try:
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        raise ValueError(f"{out}: cannot write there ({exc.strerror or exc})") from None
    return out


#: Prefix of the directory a report is written into (``.report-PID-XXXX``), inside ``--out``.
STAGE_PREFIX = ".report-"
#: Inside a stage: the previous report's files while the new one is moved in.
PREVIOUS = ".previous"
#: Inside a stage: which files the swap moves aside and in (written before the first move).
JOURNAL = "swap.json"
#: Inside a stage: the swap is complete (written after the last move).
DONE = "done"


def check_report_targets(out: Path, files: Sequence[str]) -> None:
    """Refuse (ValueError) a report file name in ``out`` that is taken by something that is
    not a file; a command calls this before its work, so the refusal does not come after
    minutes of simulation."""
    for name in files:
        target = out / name
        if (target.exists() or target.is_symlink()) and not target.is_file():
            raise ValueError(f"{target}: exists and is not a file (the report's {name}); remove it")


@contextlib.contextmanager
def staged_report(out: Path, files: Sequence[str]) -> Iterator[Path]:
    """A fresh directory inside ``out`` to write a report's ``files`` into.

    When the block ends normally, what was written there replaces the previous report in
    ``out``: the swap notes in the stage what it will move, moves the previous report's files
    aside into the stage, moves the new ones in (``report.md``, named last, last) and marks
    itself done. On any error, Ctrl-C included, it is rolled back, so ``out`` holds either the
    previous report or the new one, whole. A file of the previous report that the new one did
    not write (a figure it had no data for) goes, so no stale figure sits beside a report that
    does not describe it. When the block raises, the partial report is deleted.

    The report holds a lock (flock) on ``out`` itself throughout, so two reports into one
    ``out`` take turns, and a stage found while holding it was left by a killed report: it is
    rolled back (or, if its swap was done, removed) before this one starts. A stage whose own
    roll-back failed is left for that. A target that is not a file is refused before any
    work. Other things in ``out`` (a run's ``state/``, a repeat's ``runs/``) are never touched.
    """
    check_report_targets(out, files)
    lock = os.open(out, os.O_RDONLY)  # (a lock on the directory itself: no file left behind)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        for abandoned in sorted(out.glob(f"{STAGE_PREFIX}*")):
            if abandoned.is_dir():
                _settle(out, abandoned)
        stage = Path(tempfile.mkdtemp(prefix=f"{STAGE_PREFIX}{os.getpid()}-", dir=out))
        settled = False
        try:
            yield stage
            _swap_in(out, stage, files)
            settled = True
        except BaseException:
            settled = _roll_back(out, stage)
            raise
        finally:
            if settled:
                shutil.rmtree(stage, ignore_errors=True)
    finally:
        os.close(lock)  # (and with it the lock)


def _swap_in(out: Path, stage: Path, files: Sequence[str]) -> None:
    aside = [name for name in files if (out / name).is_file()]
    new = [name for name in files if (stage / name).is_file()]
    (stage / JOURNAL).write_text(json.dumps({"aside": aside, "new": new}), encoding="utf-8")
    previous = stage / PREVIOUS
    previous.mkdir()
    for name in aside:
        os.replace(out / name, previous / name)
    for name in new:
        os.replace(stage / name, out / name)
    (stage / DONE).touch()
    for name in aside:
        if name not in new:
            log.info("%s: removed, the new report has no such file", out / name)


def _roll_back(out: Path, stage: Path) -> bool:
    """Undo a swap that did not finish: put back every previous file moved aside, remove the
    new files that had no previous one. True when ``out`` is as before (or nothing had moved);
    False if a file could not be put back, so the stage (holding it) must stay."""
    try:
        journal = json.loads((stage / JOURNAL).read_text(encoding="utf-8"))
    except FileNotFoundError:
        return True  # nothing was moved
    except (OSError, ValueError):
        log.error("%s: the swap journal cannot be read; left for a person to sort", stage)
        return False
    if (stage / DONE).exists():
        return True
    try:
        for name in journal["new"]:
            if name not in journal["aside"] and not (stage / name).exists():
                with contextlib.suppress(FileNotFoundError):
                    os.replace(out / name, stage / name)  # (moved in: take it out again)
        for name in journal["aside"]:
            kept = stage / PREVIOUS / name
            if kept.is_file():
                os.replace(kept, out / name)
    except OSError as exc:
        log.error("%s: could not put the previous report back (%s); kept in %s", out, exc, stage)
        return False
    return True


def _settle(out: Path, stage: Path) -> None:
    """A stage a killed report left: roll its swap back (or it was done), then remove it."""
    if _roll_back(out, stage):
        if (stage / JOURNAL).exists() and not (stage / DONE).exists():
            log.warning("%s: a report was killed while moving in; the previous one is back", out)
        shutil.rmtree(stage, ignore_errors=True)


__all__ = ["check_report_targets", "output_dir", "staged_report"]
