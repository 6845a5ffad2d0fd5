"""Output folders that are all-or-nothing and never take what voxeltto did not write.

A command that writes a folder (``reconstruct --out``, ``render --out``, ``export --format
colmap``, ``demo --out``) goes through :func:`check_output_dir` before any computation and
:func:`staged_output` at the end:

* the folder may be missing (it is created, with its parents), empty, or a previous output of
  voxeltto, recognised by its manifest (``.voxeltto-output.json``, the list of every file
  written) and holding nothing else. Anything else is refused with :class:`OutputError` and left
  as it was: a folder with other files in it, a file, a folder holding one of the command's
  inputs, a read-only place;
* the new output is built in a hidden sibling ``.NAME.partial-PID-XXXX`` and swapped in as a
  whole by one rename (Linux ``renameat2(RENAME_EXCHANGE)``; elsewhere two renames), the old
  output is kept until the swap and removed after it. A reader therefore sees the old output or
  the new one, complete, never a mix; after a crash the hidden sibling is removed by the next
  run into the same folder.

Single output files (``export --out FILE``) go through :func:`check_output_file` (never an
existing file that voxeltto did not write) and :func:`voxeltto.io.atomic.atomic_path`.
Permissions follow the umask (0644 files and 0755 folders under the usual 022).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from voxeltto import __version__
from voxeltto.core.errors import OutputError
from voxeltto.io.atomic import TMP_TAG, atomic_write_text, current_umask

__all__ = ["MANIFEST", "check_output_dir", "check_output_file", "clean_stale", "is_our_output",
           "register_output", "staged_output"]

MANIFEST = ".voxeltto-output.json"
_PARTIAL, _OLD = "partial", "old"
# what reconstruct wrote before outputs had a manifest (and its export defaults): such a folder
# still counts as ours when it holds nothing else and its summary.json names voxeltto
_LEGACY_TOP = {"scene.ply", "cameras.json", "summary.json", "report.html", "scene.splat",
               "scene_export.ply", "scene_points.glb"}
_LEGACY_DIRS = {"depth": (".npy", ".png"), "conf": (".npy", ".png"), "renders": (".npy", ".png"),
                "colmap": (".txt",), "colmap_export": (".txt",)}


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


def _check_inputs(target: Path, inputs: Iterable[str | Path], what: str, *, folder: bool) -> None:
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


def _read_manifest(folder: Path) -> set[str] | None:
    try:
        data = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
        files = data["files"]
        if data.get("voxeltto_output") != 1 or not all(isinstance(f, str) for f in files):
            return None
        return set(files)
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _legacy(folder: Path) -> bool:
    try:
        s = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(s, dict) and "voxeltto" in s and "files" in s


def _foreign(folder: Path, limit: int = 5) -> list[str]:
    """Files under ``folder`` (an existing folder) that voxeltto did not write; [] when none."""
    listed = _read_manifest(folder)
    legacy = listed is None and _legacy(folder)
    out: list[str] = []
    for top in sorted(os.listdir(folder)):
        p = folder / top
        if top == MANIFEST and listed is not None:
            continue
        if p.is_dir() and not p.is_symlink():
            if top.startswith(".partial-") and (listed is not None or legacy):
                continue  # an old run's staging folder inside the output (before outputs were swapped)
            if _read_manifest(p) is not None:  # a nested output of ours (render --out out/renders_again)
                out += [f"{top}/{f}" for f in _foreign(p, limit)]
                continue
            for f in _files(p):
                rel = f"{top}/{f}"
                ok = (rel in listed) if listed is not None else (
                    legacy and top in _LEGACY_DIRS and "/" not in f and f.endswith(_LEGACY_DIRS[top]))
                if not ok:
                    out.append(rel)
        else:
            ok = (top in listed) if listed is not None else (legacy and top in _LEGACY_TOP)
            if not ok:
                out.append(top)
        if len(out) >= limit:
            break
    return out[:limit]


def is_our_output(folder: str | Path) -> bool:
    """True when ``folder`` is a folder holding only what voxeltto wrote there."""
    f = Path(folder)
    return f.is_dir() and not f.is_symlink() and (_read_manifest(f) is not None or _legacy(f)) \
        and not _foreign(f, 1)


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _stale_pid(name: str, kinds: tuple[str, ...]) -> int | None:
    """The writer's pid in a hidden staging / old / temporary name (``.X.KIND-PID-...``), else None."""
    if not name.startswith("."):
        return None
    for kind in kinds:
        tail = name.rpartition(f".{kind}-")[2] if f".{kind}-" in name else ""
        pid = tail.split("-", 1)[0]
        if pid.isdigit():
            return int(pid)
    return None


def clean_stale(target: str | Path) -> list[Path]:
    """Remove what runs that died left behind: the hidden staging / old-output siblings of
    ``target`` and, inside an output of ours, hidden staging folders and temporary files."""
    target = _real(target)
    removed: list[Path] = []

    def rm(p: Path) -> None:
        if p.is_dir() and not p.is_symlink():
            _make_removable(p)
            shutil.rmtree(p, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                p.unlink()
        removed.append(p)

    parent = target.parent
    if parent.is_dir() and not os.path.lexists(target):
        # the two-rename fallback died between its renames: the old output goes back in place
        for p in sorted(parent.glob(f".{glob_escape(target.name)}.{_OLD}-*")):
            pid = _stale_pid(p.name, (_OLD,))
            if pid is not None and not _pid_alive(pid) and p.is_dir() and _read_manifest(p) is not None:
                os.rename(p, target)
                break
    if parent.is_dir():
        for kind in (_PARTIAL, _OLD):
            for p in parent.glob(f".{glob_escape(target.name)}.{kind}-*"):
                pid = _stale_pid(p.name, (kind,))
                if pid is not None and not _pid_alive(pid) and p.is_dir() and not p.is_symlink():
                    rm(p)
    ours = target.is_dir() and not target.is_symlink() and (_read_manifest(target) is not None
                                                            or _legacy(target))
    if ours:
        for p in list(target.iterdir()):
            if p.name.startswith(".partial-") and p.is_dir():  # staging folders of the pre-swap writer
                rm(p)
                continue
            pid = _stale_pid(p.name, (_PARTIAL, _OLD, TMP_TAG))
            if pid is not None and not _pid_alive(pid):
                rm(p)
    return removed


def glob_escape(name: str) -> str:
    return "".join(f"[{c}]" if c in "*?[" else c for c in name)


def _make_removable(p: Path) -> None:
    for dirpath, _, _ in os.walk(p):
        with contextlib.suppress(OSError):
            os.chmod(dirpath, 0o700)


def check_output_dir(path: str | Path, *, inputs: Iterable[str | Path | None] = (),
                     what: str = "--out") -> Path:
    """Validate an output folder before any computation; returns its real path.

    Raises :class:`OutputError` (nothing touched) when the path is a file, holds files voxeltto
    did not write, holds or is one of ``inputs``, or cannot be written. Removes the stale staging
    folders of dead runs into it.
    """
    if str(path).strip() == "":
        raise _err(f"{what} is empty; pass a folder path")
    target = _real(path)
    if target == Path(target.anchor):
        raise _err(f"{what} {target}: the file-system root cannot be an output folder")
    if os.path.lexists(target) and not target.is_dir():
        raise _err(f"{what} {path} is a file, not a folder; pass a folder path (created if missing)")
    _check_inputs(target, inputs, what, folder=True)
    _check_creatable(target, what)
    clean_stale(target)
    if target.is_dir():
        foreign = _foreign(target)
        if foreign:
            more = ", ..." if len(foreign) == 5 else ""
            raise _err(f"{what} {path} holds files voxeltto did not write ({', '.join(foreign)}{more}); "
                       "they are left untouched: pass a new or empty folder, or move them away")
        for dirpath, _, _ in os.walk(target):  # the old output is removed after the swap
            if not os.access(dirpath, os.W_OK | os.X_OK):
                raise _err(f"{what} {path}: {dirpath} is read-only, so the previous output there cannot be "
                           "replaced; make it writable (chmod -R u+w) or pass another folder")
    return target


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
        listed = _read_manifest(target.parent) or set()
        legacy = _legacy(target.parent) and target.name in _LEGACY_TOP
        if target.name not in listed and not legacy:
            raise _err(f"{what} {path} exists and voxeltto did not write it; it is left untouched: remove it "
                       "or pass another file name")
        if not os.access(target.parent, os.W_OK | os.X_OK):
            raise _err(f"{what} {path}: {target.parent} is not writable")
    return target


def register_output(path: str | Path) -> None:
    """Add a file or folder just written inside an output folder of ours to that folder's manifest
    (so the folder keeps counting as ours); nothing when the parent is not one."""
    p = _real(path)
    listed = _read_manifest(p.parent)
    if listed is None:
        return
    new = {p.name} if not p.is_dir() else {f"{p.name}/{f}" for f in _files(p)}
    if _read_manifest(p) is not None:  # a nested output with its own manifest: counted by it
        new = set()
    _write_manifest(p.parent, sorted(listed | new))


def _write_manifest(folder: Path, files: list[str]) -> None:
    atomic_write_text(folder / MANIFEST, json.dumps(
        {"voxeltto_output": 1, "voxeltto": __version__, "files": files}, indent=1) + "\n")


def _fix_modes(root: Path) -> None:
    """mkdtemp makes 0700 folders: give the tree the umask's modes (0755 / 0644 under 022)."""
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
    """Put ``stage`` at ``target``; the previous ``target`` (if any) is removed afterwards."""
    parent = target.parent
    if not os.path.lexists(target):
        os.rename(stage, target)
        _fsync_dir(parent)
        return
    old = stage  # after the exchange the stage path holds the old output
    if not _exchange(stage, target):
        old = Path(tempfile.mkdtemp(prefix=f".{target.name}.{_OLD}-{os.getpid()}-", dir=parent))
        os.rename(target, old)  # replaces the empty placeholder folder
        os.rename(stage, target)
    _fsync_dir(parent)
    _make_removable(old)
    shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def staged_output(path: str | Path, *, inputs: Iterable[str | Path | None] = (),
                  what: str = "--out") -> Iterator[Path]:
    """Yield an empty staging folder; when the block succeeds its content becomes ``path`` as a
    whole (with a manifest of every file), replacing a previous output of ours. On an exception
    or an interrupt the staging folder is removed and ``path`` is left as it was; an ``OSError``
    while writing (disk full, permissions) becomes an :class:`OutputError` saying so."""
    target = check_output_dir(path, inputs=inputs, what=what)
    target.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{target.name}.{_PARTIAL}-{os.getpid()}-", dir=target.parent))
    try:
        yield stage
        _write_manifest(stage, sorted(_files(stage)))
        _fix_modes(stage)
        _fsync_tree(stage)
        check_output_dir(target, inputs=inputs, what=what)  # nothing foreign appeared meanwhile
        _swap_in(stage, target)
    except OSError as e:
        raise OutputError(f"{target}: writing the outputs failed ({e}); the previous content of {target} "
                          "is unchanged") from e
    finally:
        if os.path.lexists(stage):
            _make_removable(stage)
            shutil.rmtree(stage, ignore_errors=True)
