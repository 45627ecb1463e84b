"""Where a report goes: a directory this process can write, checked before the work starts.

An ``--out`` that is a file, sits under a file, or may not be written would otherwise be found
out only when the first figure is saved, after minutes of simulation (or, in a repeat, after
each worker's protocol run, whose work is then lost).
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

log = logging.getLogger(__name__)


def output_dir(out: str | Path) -> Path:
    """``out``, made with its parents if missing, shown to be a writable directory.

    Raises ValueError saying what is wrong with it.
    """
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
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
    ``out``: the previous report's files are moved aside into the stage, the new ones moved
    in (``report.md``, named last, last), and on any error, Ctrl-C included, everything is
    moved back, so ``out`` holds either the previous report or the new one, whole. A file of
    the previous report that the new one did not write (a figure it had no data for) goes,
    so no stale figure sits beside a report that does not describe it. When the block
    raises, the partial report is deleted. A target that is not a file is refused before any
    work. A stage left by a killed process is removed at the next report into ``out``, after
    putting back any previous file it held that ``out`` lacks. Other things in ``out`` (a
    run's ``state/``, a repeat's ``runs/``) are never touched.
    """
    check_report_targets(out, files)
    _clear_abandoned_stages(out, files)
    stage = Path(tempfile.mkdtemp(prefix=f"{STAGE_PREFIX}{os.getpid()}-", dir=out))
    try:
        yield stage
        _swap_in(out, stage, files)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _swap_in(out: Path, stage: Path, files: Sequence[str]) -> None:
    previous = stage / PREVIOUS
    previous.mkdir()
    aside: list[str] = []
    moved: list[str] = []
    try:
        for name in files:
            if (out / name).is_file():
                os.replace(out / name, previous / name)
                aside.append(name)
        for name in files:
            if (stage / name).is_file():
                os.replace(stage / name, out / name)
                moved.append(name)
    except BaseException:
        for name in moved:
            with contextlib.suppress(OSError):
                os.replace(out / name, stage / name)
        for name in aside:
            with contextlib.suppress(OSError):
                os.replace(previous / name, out / name)
        raise
    for name in aside:
        if name not in moved:
            log.info("%s: removed, the new report has no such file", out / name)


def _clear_abandoned_stages(out: Path, files: Sequence[str]) -> None:
    """Remove the stages of reports whose process is gone (killed mid-report), restoring a
    previous file one of them had moved aside if ``out`` has none."""
    for stage in out.glob(f"{STAGE_PREFIX}*"):
        pid_text = stage.name[len(STAGE_PREFIX) :].split("-", 1)[0]
        if not stage.is_dir() or not pid_text.isdigit() or _alive(int(pid_text)):
            continue
        for name in files:
            kept = stage / PREVIOUS / name
            if kept.is_file() and not (out / name).exists():
                os.replace(kept, out / name)
                log.warning("%s: put back from a report that was killed", out / name)
        shutil.rmtree(stage, ignore_errors=True)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


__all__ = ["check_report_targets", "output_dir", "staged_report"]
