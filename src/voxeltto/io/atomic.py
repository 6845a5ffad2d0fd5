"""Atomic file writes, and the names of voxeltto's own temporary entries.

:func:`atomic_path` writes to a temporary file in the target folder, fsyncs it, then renames it
over the target: a crash or exception mid-write leaves the previous file (or nothing), never a
half-written one. The file gets the mode a plain ``open(path, "w")`` would give it (0644 under the
usual umask 022), not the temporary file's 0600.

Every temporary entry voxeltto creates beside a target (these files, the staging and old-output
folders of :mod:`voxeltto.io.outdir`, checkpoint staging) is named by :func:`owned_name`:
``.BASE.KIND-PID-RAND-CHECK`` where ``RAND`` is random and ``CHECK`` a hash of the rest. A later run
removes such an entry only when :func:`parse_owned` accepts its name (the check matches) and its
writer ``PID`` is gone, so a user's ``.draft.tmp-99999-a`` or ``.out.old-1-mybackup`` is never
mistaken for a leftover of ours.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

__all__ = ["TMP_TAG", "Owned", "atomic_path", "atomic_write_bytes", "atomic_write_text", "current_umask",
           "owned_name", "parse_owned", "pid_alive"]

TMP_TAG = "tmp"  # temporary files are named .NAME.tmp-PID-RAND-CHECK.tmp
_TMP_SUFFIX = ".tmp"


class Owned(NamedTuple):
    """What an owned name says: the entry it stands beside (``base``), its kind and writer pid."""

    base: str
    kind: str
    pid: int


def _check(base: str, kind: str, pid: int, rand: str) -> str:
    return hashlib.sha256(f"voxeltto\0{base}\0{kind}\0{pid}\0{rand}".encode()).hexdigest()[:10]


def owned_name(base: str, kind: str, pid: int | None = None) -> str:
    """A fresh name ``.BASE.KIND-PID-RAND-CHECK`` for a temporary entry of this process."""
    pid = os.getpid() if pid is None else pid
    rand = secrets.token_hex(6)
    return f".{base}.{kind}-{pid}-{rand}-{_check(base, kind, pid, rand)}"


def parse_owned(name: str, kinds: tuple[str, ...]) -> Owned | None:
    """The parts of a name made by :func:`owned_name` with one of ``kinds`` (a ``.tmp`` suffix
    allowed), or None for any other name, however similar."""
    if name.endswith(_TMP_SUFFIX):
        name = name[: -len(_TMP_SUFFIX)]
    if not name.startswith("."):
        return None
    head, _, tail = name[1:].rpartition("-")  # tail: CHECK
    head, _, rand = head.rpartition("-")
    head, _, pid = head.rpartition("-")
    base, _, kind = head.rpartition(".")
    if not (base and kind in kinds and pid.isdigit() and len(rand) == 12):
        return None
    if not secrets.compare_digest(tail, _check(base, kind, int(pid), rand)):
        return None
    return Owned(base, kind, int(pid))


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (this one included)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = path.parent / (owned_name(path.name, TMP_TAG) + _TMP_SUFFIX)
    os.close(os.open(tmp_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp_path, 0o666 & ~current_umask())
        os.replace(tmp_path, path)
    except OSError as e:  # for the message (voxeltto.io.outdir.write_failed): how far it got
        with contextlib.suppress(OSError):
            e.bytes_written = os.path.getsize(tmp_path)
        raise
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()


def current_umask() -> int:
    """The process umask (read by setting and restoring it)."""
    m = os.umask(0o022)
    os.umask(m)
    return m


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))
