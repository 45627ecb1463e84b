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


@contextlib.contextmanager
def staged_report(out: Path, files: Sequence[str]) -> Iterator[Path]:
    """A fresh directory inside ``out`` to write a report's ``files`` into.

    When the block ends normally, what was written there replaces the previous report in
    ``out``: each file is moved in with :func:`os.replace` (whole or not at all), the one
    named last (``report.md``) last, and any of ``files`` the new report did not write (a
    figure it had no data for) is removed, so no stale figure sits beside a report that does
    not describe it. When the block raises, ``out`` keeps the previous report, whole, and the
    partial one is deleted. Other things in ``out`` (a run's ``state/``, a repeat's
    ``runs/``) are never touched.
    """
    stage = Path(tempfile.mkdtemp(prefix=".report-", dir=out))
    try:
        yield stage
        written = [name for name in files if (stage / name).is_file()]
        for name in files:
            if name not in written and (out / name).is_file():
                log.info("%s: removed, the new report has no such file", out / name)
                (out / name).unlink()
        for name in written:
            os.replace(stage / name, out / name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


__all__ = ["output_dir", "staged_report"]
