"""Damage in the store's write-ahead log, found before SQLite opens the store.

SQLite reads a WAL's frames up to the first one whose checksum fails and ignores the rest, by
design: a crash can only tear the frames written last. A flipped bit in the middle of the log
(an SD card going bad, a bad copy) is treated the same way, so every commit after it vanishes
without an error, and the next writer's checkpoint makes the loss permanent. This module reads
the log as SQLite's recovery would (https://www.sqlite.org/fileformat.html, "The
Write-Ahead Log") and tells damage from a torn tail: commits of the current log generation
(their salts match the header's) after the first bad frame were acknowledged, so losing them
is data loss, not crash recovery.

A torn tail has at most one such commit after the break: a power loss while the last
transaction was being synced can leave its commit frame on disk and an earlier frame torn,
and that transaction was never acknowledged. Two or more commits after the break are damage.

The checksum is SQLite's: over 32-bit words taken in pairs ``(a, b)``, ``s0 += a + s1`` and
``s1 += b + s0`` modulo 2**32, carried from the header through every frame. As a linear
recurrence it is computed per frame with numpy (``s' = M s + u`` with ``M = [[1, 1], [1, 2]]``),
so a 4 MB log takes milliseconds.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

_MAGIC_LE = 0x377F0682  # checksums over little-endian words
_MAGIC_BE = 0x377F0683  # over big-endian words
_HEADER = 32
_FRAME_HEADER = 24
_MASK = np.uint64(0xFFFFFFFF)


@dataclass(frozen=True)
class WalDamage:
    """Where the log breaks, and what SQLite would drop after it."""

    path: Path
    frame: int  # 1-based index of the first frame that fails its check; 0: the header
    frames: int  # frames of the current generation in the file (with a bad header: all)
    commits_after: int  # commit frames of the current generation after the break

    def describe(self) -> str:
        if self.frame == 0:
            where = (
                f"the write-ahead log's header is damaged, so SQLite would ignore all "
                f"{self.frames} frames in it (every commit since the last checkpoint)"
            )
        else:
            where = (
                f"the write-ahead log is damaged at frame {self.frame} of {self.frames}, and "
                f"{self.commits_after} commits after it would be lost: SQLite reads the log "
                "only up to the damage"
            )
        db = self.path.with_name(self.path.name.removesuffix("-wal"))
        return (
            f"{self.path}: {where}. Nothing was changed. Keep a copy of the state directory; "
            f"to go on with what SQLite can read, run: sqlite3 {db} "
            "'PRAGMA wal_checkpoint(TRUNCATE)'"
        )


#: The last answer per log, while its size and mtime stay the same (``serve`` opens the
#: store for each request; a log is read again only once it changed).
_CHECKED: dict[Path, tuple[int, int, WalDamage | None]] = {}


def check_wal(db_path: Path) -> WalDamage | None:
    """The damage in ``db_path``'s WAL (``<db>-wal``) that would lose commits, else None (no
    log, an empty one, a clean one, or one whose only fault is a torn tail)."""
    wal = db_path.with_name(db_path.name + "-wal")
    try:
        stat = wal.stat()
        seen = _CHECKED.get(wal)
        if seen is not None and seen[:2] == (stat.st_size, stat.st_mtime_ns):
            return seen[2]
        data = wal.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        log.warning("%s: cannot read the write-ahead log to check it: %s", wal, exc)
        return None
    found = _damage(wal, data)
    if len(_CHECKED) > 64:
        _CHECKED.clear()
    _CHECKED[wal] = (stat.st_size, stat.st_mtime_ns, found)
    return found


def _damage(wal: Path, data: bytes) -> WalDamage | None:
    if len(data) < _HEADER:
        return None
    magic = int.from_bytes(data[0:4], "big")
    page_size = int.from_bytes(data[8:12], "big")
    frame_size = _FRAME_HEADER + page_size
    frames_in_file = (len(data) - _HEADER) // frame_size if page_size else 0
    if magic not in (_MAGIC_LE, _MAGIC_BE) or not _valid_page_size(page_size):
        # SQLite ignores the whole log; nothing in it can be read, so all of it is lost
        return WalDamage(wal, 0, frames_in_file, frames_in_file) if frames_in_file > 1 else None
    order = "<" if magic == _MAGIC_LE else ">"
    words = np.dtype(f"{order}u4")
    salts = data[16:24]
    s = _checksum(np.frombuffer(data, words, count=6), np.zeros(2, np.uint64))
    if (int(s[0]), int(s[1])) != _stored(data, 24):
        return WalDamage(wal, 0, frames_in_file, frames_in_file) if frames_in_file > 1 else None
    broken: int | None = None
    frames = commits_after = 0
    for i in range(frames_in_file):
        at = _HEADER + i * frame_size
        header = data[at : at + _FRAME_HEADER]
        if header[8:16] != salts:
            break  # a frame of an earlier generation: the log ends here
        frames += 1
        committed = int.from_bytes(header[4:8], "big") != 0
        if broken is not None:
            commits_after += committed
            continue
        body = np.frombuffer(data, words, count=page_size // 4, offset=at + _FRAME_HEADER)
        head = np.frombuffer(header, words, count=2)
        s = _checksum(body, _checksum(head, s))
        if (int(s[0]), int(s[1])) != _stored(header, 16):
            broken = i + 1
    if broken is None or commits_after < 2:
        return None
    return WalDamage(wal, broken, frames, commits_after)


def _valid_page_size(size: int) -> bool:
    return 512 <= size <= 65536 and size & (size - 1) == 0


def _stored(data: bytes, at: int) -> tuple[int, int]:
    return int.from_bytes(data[at : at + 4], "big"), int.from_bytes(data[at + 4 : at + 8], "big")


# (M**k for the pair counts a page can have, built once per count: M = [[1, 1], [1, 2]])
_POWERS: dict[int, np.ndarray] = {}


def _powers(n: int) -> np.ndarray:
    """``M**k`` for k = 0..n, uint64 (all arithmetic wraps mod 2**64, and so mod 2**32)."""
    got = _POWERS.get(n)
    if got is None:
        m = np.array([[1, 1], [1, 2]], dtype=np.uint64)
        got = np.empty((n + 1, 2, 2), dtype=np.uint64)
        got[0] = np.eye(2, dtype=np.uint64)
        with np.errstate(over="ignore"):
            for k in range(1, n + 1):
                got[k] = (got[k - 1] @ m) & _MASK
        _POWERS[n] = got
    return got


def _checksum(words: np.ndarray, state: np.ndarray) -> np.ndarray:
    """SQLite's WAL checksum of ``words`` (32-bit, an even count) carried on from ``state``."""
    pairs = words.astype(np.uint64).reshape(-1, 2)
    n = len(pairs)
    # one step: s0' = s0 + s1 + a, s1' = s0' + s1 + b, i.e. s' = M s + (a, a + b)
    u = np.stack([pairs[:, 0], pairs[:, 0] + pairs[:, 1]], axis=1)
    p = _powers(n)
    with np.errstate(over="ignore"):
        # s_n = M**n s_0 + sum_i M**(n - 1 - i) u_i
        total = p[n] @ state
        total = total + np.einsum("kij,kj->i", p[n - 1 :: -1][:n], u)
    result: np.ndarray = total & _MASK
    return result


__all__ = ["WalDamage", "check_wal"]
