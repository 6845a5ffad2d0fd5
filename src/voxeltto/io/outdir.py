"""Output folders that are all-or-nothing and never take what voxeltto did not write.

The ownership rule, the same for every command that writes (reconstruct, render, export, demo,
eval, train):

* A folder is ours only when its manifest (``.voxeltto-output.json``) says so: the manifest lists
  every file the command wrote, and voxeltto deletes or replaces only what it lists. There is no
  guessing by name: a folder without a manifest is the user's, whatever it holds.
* Temporary entries (staging folders, an old output on its way out, half-written files) carry an
  owned name (:func:`voxeltto.io.atomic.owned_name`: a random part and a check hash) and their
  writer's pid. A later run removes one only when its name passes the check and its writer is
  gone; a user's ``.draft.tmp-99999-a`` or ``.out.old-1-mybackup`` is left alone.
* Another voxeltto output nested inside an output folder (``render --out sc1/renders_again``) is
  not part of it: replacing ``sc1`` would delete it, so the command is refused up front with one
  line. What a command adds to a scene folder on purpose (``export``'s default files) is added to
  that folder's manifest (:func:`register_output`) and replaced with it.

A command that writes a folder goes through :func:`check_output_dir` before any computation and
:func:`staged_output` at the end:

* the folder may be missing (it is created, with its parents), empty, or a previous output of
  voxeltto holding nothing else. Anything else is refused with :class:`OutputError` and left as it
  was: a folder with other files in it, a file, a folder holding one of the command's inputs, a
  read-only place;
* the new output is built in a hidden sibling (an owned name of kind ``partial``) and swapped in as
  a whole by one rename (Linux ``renameat2(RENAME_EXCHANGE)``; elsewhere two renames), with Ctrl-C
  held during the swap (:func:`voxeltto.core.interrupts.critical`). The old output is kept until
  the swap and its listed files removed after it. A reader therefore sees the old output or the
  new one, complete, never a mix; after a crash the next run into the same folder removes the
  hidden sibling (or, when the crash fell between the two renames of the fallback, puts the old
  output back).

Single output files (``export --out FILE``) go through :func:`check_output_file` (never an
existing file that voxeltto did not write) and :func:`voxeltto.io.atomic.atomic_path`.
Permissions follow the umask (0644 files and 0755 folders under the usual 022). A write that
fails (disk full, permissions) is an :class:`OutputError` naming the path and, for a full disk,
the space that is free and the space the output needs (:func:`write_failed`).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import shutil
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path

from voxeltto import __version__
from voxeltto.core import interrupts
from voxeltto.core.errors import OutputError, VoxelTTOWarning
from voxeltto.io.atomic import TMP_TAG, atomic_write_text, current_umask, owned_name, parse_owned, pid_alive

__all__ = ["MANIFEST", "check_output_dir", "check_output_file", "claim_output_dir", "clean_stale",
           "is_our_output", "register_output", "staged_output", "write_failed"]

MANIFEST = ".voxeltto-output.json"
_PARTIAL, _OLD = "partial", "old"
_KINDS = (_PARTIAL, _OLD, TMP_TAG)


def _err(msg: str) -> OutputError:
    return OutputError(msg)


def _real(p: str | Path) -> Path:
    return Path(os.path.realpath(Path(p).expanduser()))


def _existing_ancestor(p: Path) -> Path:
    a = p
    while not os.path.lexists(a):
        a = a.parent
    return a


def _check_creatable(target: Path, what: str) -> None:
    anc = _existing_ancestor(target.parent)
    if not anc.is_dir():
        raise _err(f"{what} {target}: {anc} is a file, not a folder; choose another path")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise _err(f"{what} {target}: {anc} is not writable; choose a folder you can write to")


def _check_inputs(target: Path, inputs: Iterable[str | Path | None], what: str, *, folder: bool) -> None:
    for inp in inputs:
        if inp is None:
            continue
        r = _real(inp)
        if r == target or (folder and target in r.parents):
            raise _err(f"{what} {target} {'holds' if r != target else 'is'} the input {inp}; voxeltto never "
                       f"writes over its inputs: choose another {what}")


def _files(root: Path) -> Iterator[str]:
    """Every non-folder entry under ``root`` (relative, posix), symlinks not followed."""
    for dirpath, dirnames, filenames in os.walk(root):
        rel = Path(dirpath).relative_to(root)
        for n in filenames + [d for d in dirnames if os.path.islink(os.path.join(dirpath, d))]:
            yield (rel / n).as_posix()


def _manifest(folder: Path) -> dict | None:
    try:
        data = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
        if data.get("voxeltto_output") != 1 or not all(isinstance(f, str) for f in data["files"]):
            return None
        return data
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def _read_manifest(folder: Path) -> set[str] | None:
    data = _manifest(folder)
    return None if data is None else set(data["files"])


def _foreign(folder: Path, limit: int = 5) -> tuple[list[str], list[str]]:
    """(files voxeltto did not write, nested outputs of other voxeltto commands) under ``folder``
    (an existing folder), each at most ``limit`` long."""
    listed = _read_manifest(folder)
    out: list[str] = []
    nested: list[str] = []
    for top in sorted(os.listdir(folder)):
        p = folder / top
        if top == MANIFEST and listed is not None:
            continue
        if p.is_dir() and not p.is_symlink():
            files = list(_files(p))
            if listed is not None and files and all(f"{top}/{f}" in listed for f in files):
                continue  # the output's own subfolder (an export registered into it included)
            if _read_manifest(p) is not None:
                nested.append(f"{top}/")
                continue
            out += [f"{top}/{f}" for f in files if listed is None or f"{top}/{f}" not in listed]
            if not files:
                out.append(f"{top}/")
        elif listed is None or top not in listed:
            out.append(top)
        if len(out) >= limit or len(nested) >= limit:
            break
    return out[:limit], nested[:limit]


def is_our_output(folder: str | Path) -> bool:
    """True when ``folder`` is a folder holding only what voxeltto wrote there (its manifest)."""
    f = Path(folder)
    return f.is_dir() and not f.is_symlink() and _read_manifest(f) is not None and _foreign(f, 1) == ([], [])


def _remove_owned(folder: Path) -> list[str]:
    """Remove a folder of ours: with a manifest, the files it lists and the folders that held
    them, once empty; without one (a staging folder that never got its manifest), everything, as
    all of it was written by the run that named it. Returns (some of) what was left, [] when the
    folder is gone."""
    _make_removable(folder)
    listed = _read_manifest(folder)
    if listed is None:
        shutil.rmtree(folder, ignore_errors=True)
    else:
        dirs = {folder}
        for rel in sorted(listed | {MANIFEST}):
            dirs.update(folder / a for a in Path(rel).parents if a != Path("."))
            with contextlib.suppress(OSError):
                os.unlink(folder / rel)
        for d in sorted(dirs, key=lambda d: -len(d.parts)):
            with contextlib.suppress(OSError):
                os.rmdir(d)
    if not os.path.lexists(folder):
        return []
    return sorted(_files(folder))[:5] or ["its empty folders"]


def _warn_left(folder: Path, left: list[str]) -> None:
    warnings.warn(f"the previous output, moved aside to {folder}, could not be removed in full "
                  f"({', '.join(left)}): remove that folder yourself", VoxelTTOWarning, stacklevel=3)


def _stale(p: Path, base: str, kinds: tuple[str, ...]) -> bool:
    """An entry of ours beside (or inside) ``base`` whose writer is gone."""
    o = parse_owned(p.name, kinds)
    return o is not None and o.base == base and not pid_alive(o.pid)


def clean_stale(target: str | Path) -> list[Path]:
    """Remove what runs that died left behind: the hidden staging / old-output siblings of
    ``target`` (owned names, dead writers) and, inside an output of ours, the owned temporary
    entries of dead writers. Nothing else is touched."""
    target = _real(target)
    removed: list[Path] = []
    parent = target.parent
    if not parent.is_dir():
        return removed
    siblings = [p for p in parent.iterdir() if p.name.startswith(f".{target.name}.")]
    if not os.path.lexists(target):
        # the two-rename fallback died between its renames: the old output goes back in place
        for p in sorted(siblings):
            if _stale(p, target.name, (_OLD,)) and p.is_dir() and _read_manifest(p) is not None:
                os.rename(p, target)
                siblings.remove(p)
                break
    for p in siblings:
        if _stale(p, target.name, (_PARTIAL, _OLD)) and p.is_dir() and not p.is_symlink():
            left = _remove_owned(p)
            if left:
                _warn_left(p, left)
            removed.append(p)
    if target.is_dir() and not target.is_symlink() and _read_manifest(target) is not None:
        for p in list(target.iterdir()):
            o = parse_owned(p.name, _KINDS)
            if o is None or pid_alive(o.pid):
                continue
            if p.is_dir() and not p.is_symlink():
                _remove_owned(p)
            else:
                with contextlib.suppress(OSError):
                    p.unlink()
            removed.append(p)
    return removed


def _make_removable(p: Path) -> None:
    for dirpath, _, _ in os.walk(p):
        with contextlib.suppress(OSError):
            os.chmod(dirpath, 0o700)


def _folder_path(path: str | Path, inputs: Iterable[str | Path | None], what: str) -> Path:
    """The real path of an output folder that may be created there; raises :class:`OutputError`
    for an empty path, the root, a file, a folder holding an input, or a place not writable."""
    if str(path).strip() == "":
        raise _err(f"{what} is empty; pass a folder path")
    target = _real(path)
    if target == Path(target.anchor):
        raise _err(f"{what} {target}: the file-system root cannot be an output folder")
    if os.path.lexists(target) and not target.is_dir():
        raise _err(f"{what} {path} is a file, not a folder; pass a folder path (created if missing)")
    _check_inputs(target, inputs, what, folder=True)
    _check_creatable(target, what)
    return target


def check_output_dir(path: str | Path, *, inputs: Iterable[str | Path | None] = (),
                     what: str = "--out") -> Path:
    """Validate an output folder before any computation; returns its real path.

    Raises :class:`OutputError` (nothing touched) when the path is a file, holds files voxeltto
    did not write or another voxeltto output, holds or is one of ``inputs``, or cannot be
    written. Removes the stale temporary entries of dead runs into it (:func:`clean_stale`).
    """
    target = _folder_path(path, inputs, what)
    clean_stale(target)
    if target.is_dir():
        data = _manifest(target)
        if data is not None and data.get("live"):
            raise _err(f"{what} {path} is the working folder of voxeltto {data.get('command', '?')}; it is "
                       "left untouched: pass another folder")
        busy = [o.pid for o in (parse_owned(n, _KINDS) for n in os.listdir(target)) if o is not None]
        if busy:  # clean_stale removed those of dead writers
            raise _err(f"{what} {path} is being written by another voxeltto process (pid {busy[0]}); wait "
                       "for it to finish or pass another folder")
        foreign, nested = _foreign(target)
        if nested:
            raise _err(f"{what} {path} holds {', '.join(nested)}, the output of another voxeltto command, "
                       "which replacing it would delete; it is left untouched: move it out or pass another "
                       "folder")
        if foreign:
            more = ", ..." if len(foreign) == 5 else ""
            raise _err(f"{what} {path} holds files voxeltto did not write ({', '.join(foreign)}{more}); "
                       "they are left untouched: pass a new or empty folder, or move them away")
        empty = not any(target.iterdir())
        for dirpath, _, _ in os.walk(target):  # the old output is removed after the swap
            if not os.access(dirpath, os.W_OK | os.X_OK):
                if empty:
                    raise _err(f"{what} {path} is read-only; make it writable or pass another folder")
                raise _err(f"{what} {path}: {dirpath} is read-only, so the previous output there cannot be "
                           "replaced; make it writable (chmod -R u+w) or pass another folder")
    return target


def _check_claim(path: str | Path, command: str, inputs: Iterable[str | Path | None], what: str
                 ) -> tuple[Path, bool]:
    """(real path, whether it is already this command's working folder); raises as
    :func:`claim_output_dir` would, touching nothing."""
    target = _folder_path(path, inputs, what)
    if not target.is_dir() or not any(target.iterdir()):
        return target, False
    data = _manifest(target)
    if data is not None and data.get("live") and data.get("command") == command:
        if not os.access(target, os.W_OK | os.X_OK):
            raise _err(f"{what} {path} is read-only; make it writable or pass another folder")
        return target, True
    if data is not None:
        raise _err(f"{what} {path} is an output of voxeltto {data.get('command', 'another command')}, not of "
                   f"voxeltto {command}; it is left untouched: pass another folder")
    foreign = sorted(os.listdir(target))[:5]
    more = ", ..." if len(foreign) == 5 else ""
    raise _err(f"{what} {path} holds files voxeltto did not write ({', '.join(foreign)}{more}) and is not an "
               f"earlier voxeltto {command} folder; they are left untouched: pass a new or empty folder")


def claim_output_dir(path: str | Path, *, command: str, inputs: Iterable[str | Path | None] = (),
                     what: str = "--out", check_only: bool = False) -> bool:
    """The working folder of a command that writes as it goes (``train``, ``eval``): it must be
    missing, empty or an earlier working folder of the same ``command`` (its manifest says so;
    that command may then add to it and rewrite its own files, e.g. to resume). Anything else is
    refused with :class:`OutputError`, touching nothing. Unless ``check_only``, the folder is
    created and its manifest written (``"live": true``: the folder is the command's, and other
    commands refuse it). Returns whether it was already this command's folder."""
    target, ours = _check_claim(path, command, inputs, what)
    if check_only:
        return ours
    if not ours:
        try:
            target.mkdir(parents=True, exist_ok=True)
            _write_manifest(target, [], command, live=True)
        except OSError as e:
            raise write_failed(target, e) from e
    return ours


def check_output_file(path: str | Path, *, inputs: Iterable[str | Path | None] = (), what: str = "--out",
                      suffixes: tuple[str, ...] = ()) -> Path:
    """Validate an output file path before any computation; returns its real path. ``suffixes``:
    the usual ones, for the message's example.

    An existing file is replaced only when voxeltto wrote it (listed in the manifest of its
    folder); never a folder, an input or a file of the user's.
    """
    p = Path(path).expanduser()
    if str(path).strip() == "":
        raise _err(f"{what} is empty; pass a file path")
    target = _real(p)
    if target.is_dir():
        hint = f" such as {Path(path) / ('out' + suffixes[0])}" if suffixes else ""
        raise _err(f"{what} {path} is a folder; pass a file path{hint}")
    _check_inputs(target, inputs, what, folder=False)
    _check_creatable(target, what)
    if os.path.lexists(target):
        if target.name not in (_read_manifest(target.parent) or set()):
            raise _err(f"{what} {path} exists and voxeltto did not write it; it is left untouched: remove it "
                       "or pass another file name")
        if not os.access(target.parent, os.W_OK | os.X_OK):
            raise _err(f"{what} {path}: {target.parent} is not writable")
    return target


def register_output(path: str | Path) -> None:
    """Add a file or folder just written inside an output folder of ours to that folder's
    manifest, so that it is part of that output (kept as ours, replaced with it); nothing when
    the parent is not one."""
    p = _real(path)
    data = _manifest(p.parent)
    if data is None:
        return
    new = {p.name} if not p.is_dir() else {f"{p.name}/{f}" for f in _files(p)}
    _write_manifest(p.parent, sorted(set(data["files"]) | new), data.get("command"))


def _write_manifest(folder: Path, files: list[str], command: str | None = None, *,
                    live: bool = False) -> None:
    """The manifest: the files written, the command that wrote them; ``live``: a working folder the
    command writes as it goes (:func:`claim_output_dir`)."""
    doc: dict = {"voxeltto_output": 1, "voxeltto": __version__, "files": files}
    if command:
        doc["command"] = command
    if live:
        doc["live"] = True
    atomic_write_text(folder / MANIFEST, json.dumps(doc, indent=1) + "\n")


def _fix_modes(root: Path) -> None:
    """The staging folder is made 0700: give the tree the umask's modes (0755 / 0644 under 022)."""
    um = current_umask()
    for dirpath, _, filenames in os.walk(root):
        os.chmod(dirpath, 0o777 & ~um)
        for n in filenames:
            f = os.path.join(dirpath, n)
            if not os.path.islink(f):
                os.chmod(f, 0o666 & ~um)


def _fsync_tree(root: Path) -> None:
    for dirpath, _, filenames in os.walk(root, topdown=False):
        for n in filenames:
            with contextlib.suppress(OSError), open(os.path.join(dirpath, n), "rb") as f:
                os.fsync(f.fileno())
        _fsync_dir(Path(dirpath))


def _fsync_dir(d: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2); False where the system cannot."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    r = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if r == 0:
        return True
    e = ctypes.get_errno()
    if e in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(e, os.strerror(e), str(b))


def _swap_in(stage: Path, target: Path) -> None:
    """Put ``stage`` at ``target`` (Ctrl-C held meanwhile); the files of the previous ``target``
    (if any) are removed afterwards, and what cannot be removed is named in a warning."""
    parent = target.parent
    with interrupts.critical():
        if not os.path.lexists(target):
            os.rename(stage, target)
            _fsync_dir(parent)
            interrupts.record_written(target)
            return
        old = stage  # after the exchange the stage path holds the old output
        if not _exchange(stage, target):
            old = parent / owned_name(target.name, _OLD)
            os.rename(target, old)
            try:
                os.rename(stage, target)
            except OSError:
                os.rename(old, target)  # the previous output back in place
                raise
        _fsync_dir(parent)
        interrupts.record_written(target)
        left = _remove_owned(old)
    if left:
        _warn_left(old, left)


def _tree_bytes(root: Path) -> int:
    total = 0
    for dirpath, _, filenames in os.walk(root):
        for n in filenames:
            with contextlib.suppress(OSError):
                total += os.lstat(os.path.join(dirpath, n)).st_size
    return total


def _mb(n: float) -> str:
    return f"{n / 1e6:.1f} MB" if n < 1e9 else f"{n / 1e9:.2f} GB"


def write_failed(path: str | Path, e: OSError, *, needed: int | None = None, kept: str = "") -> OutputError:
    """The one-line error for an ``OSError`` while writing ``path``: what failed and, for a full
    disk, the free space there and the space needed (``needed`` bytes: at least what was being
    written). ``kept`` says what is left as it was."""
    path = Path(path)
    msg = f"writing {path} failed: {e.strerror or e}"
    needed = needed or getattr(e, "bytes_written", None)
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        try:
            free = shutil.disk_usage(_existing_ancestor(path.parent)).free
            msg += f" ({_mb(free)} free there"
            msg += f"; this output needs more than the {_mb(needed)} written before it stopped)" if needed \
                else ")"
        except OSError:
            pass
        msg += "; free some space or write elsewhere"
    return OutputError(msg + (f"; {kept}" if kept else ""))


@contextlib.contextmanager
def staged_output(path: str | Path, *, inputs: Iterable[str | Path | None] = (),
                  what: str = "--out", command: str | None = None) -> Iterator[Path]:
    """Yield an empty staging folder; when the block succeeds its content becomes ``path`` as a
    whole (with a manifest of every file, and the ``command`` that wrote it), replacing a
    previous output of ours. On an exception or an interrupt the staging folder is removed and
    ``path`` is left as it was; an ``OSError`` while writing (disk full, permissions) becomes an
    :class:`OutputError` saying so (:func:`write_failed`)."""
    target = check_output_dir(path, inputs=inputs, what=what)
    existed = target.is_dir() and any(target.iterdir())
    kept = f"the previous output in {target} is unchanged" if existed else f"nothing was written to {target}"
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        stage = target.parent / owned_name(target.name, _PARTIAL)
        stage.mkdir(mode=0o700)
    except OSError as e:
        raise write_failed(target, e, kept=kept) from e
    swapped = False
    try:
        yield stage
        _write_manifest(stage, sorted(_files(stage)), command)
        _fix_modes(stage)
        _fsync_tree(stage)
        check_output_dir(target, inputs=inputs, what=what)  # nothing foreign appeared meanwhile
        if interrupts.requested():  # an interrupt a library swallowed: do not swap in
            raise KeyboardInterrupt
        _swap_in(stage, target)
        swapped = True  # the stage path now holds the old output's leftovers, if any: kept
    except OSError as e:
        raise write_failed(target, e, needed=_tree_bytes(stage) if os.path.lexists(stage) else None,
                           kept=kept) from e
    finally:
        if not swapped and os.path.lexists(stage):  # all of it written by this run
            _make_removable(stage)
            shutil.rmtree(stage, ignore_errors=True)
