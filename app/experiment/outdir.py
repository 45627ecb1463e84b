"""Where a report goes: a directory this process can write, checked before the work starts.

An ``--out`` that is a file, sits under a file, or may not be written would otherwise be found
out only when the first figure is saved, after minutes of simulation (or, in a repeat, after
each worker's protocol run, whose work is then lost).
"""

from __future__ import annotations

import tempfile
from pathlib import Path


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


__all__ = ["output_dir"]
