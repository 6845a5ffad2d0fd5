"""Ctrl-C and SIGTERM for the command line: one handler, from the first moment to the last.

The CLI installs :func:`install` before it imports anything heavy (torch, numba). The handler
has two phases:

* **starting** (imports, argument parsing): nothing has been written, so the process prints one
  line and ends at once with exit code 130. A ``KeyboardInterrupt`` raised inside an import can be
  swallowed by a library's ``except BaseException`` and leave a half-imported module behind (the
  run then fails much later with an unrelated error); ending at once avoids that.
* **running** (:func:`running`): the first signal raises ``KeyboardInterrupt`` (``Terminated``
  for SIGTERM) in the main thread, so that every ``finally`` runs and removes its staging folder.
  Further signals are ignored while that unwinds. Code that must not be cut in half (the swap of a
  finished output into place) runs under :func:`critical`: a signal arriving there is held and
  raised when the block ends.

What was written before the interrupt is recorded with :func:`record_written` (the outputs
swapped into place, the checkpoints saved), so the CLI can say "interrupted after writing OUT"
and exit 0 instead of claiming that nothing was written. :func:`requested` tells whether a signal
arrived, so that an exception an interrupt provoked inside a library (a ``SystemError`` out of a
compiled kernel, a ``RecursionError`` out of a half-finished import) is reported as the interrupt
it is.

A ``KeyboardInterrupt`` raised where Python cannot propagate it (inside an at-fork callback, a
``__del__``, a weakref callback) is swallowed and reported as an "Exception ignored" traceback;
the hook that :func:`install` sets for those sends the signal once more, from a helper thread
after the hook has returned, so that it is raised at the main thread's next ordinary step.

The state is per process; :func:`install` starts it afresh and returns a function that restores
the previous handlers (for callers that run commands in process, such as the tests).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = ["Terminated", "critical", "handled", "ignore", "install", "record_written", "requested",
           "running", "written"]


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that the same clean-up runs."""


class _State:
    def __init__(self) -> None:
        self.phase = "off"  # off | starting | running
        self.name = "voxeltto"
        self.requested: int | None = None  # the signal that arrived
        self.held: int | None = None  # a signal held by critical()
        self.depth = 0  # nesting of critical()
        self.written: list[Path] = []
        self.redelivered = 0  # signals sent again after being swallowed (_unraisable)
        self.interrupted = False  # a signal arrived in the running phase (the run is unwinding)


_state = _State()


def _handler(signum, frame) -> None:
    st = _state
    if st.phase == "starting":
        sys.stderr.write(f"\n{st.name}: interrupted, nothing written\n")
        sys.stderr.flush()
        os._exit(130)
    if st.requested is not None:
        return  # already unwinding: let the clean-up finish
    if st.depth:
        st.held = signum
        return
    st.requested = signum
    st.interrupted = True
    raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def _unraisable(info) -> None:
    """``sys.unraisablehook``: our own interrupt, swallowed where it could not propagate, is sent
    again (at most 3 times) to the main thread by a helper thread once this hook has returned
    (50 ms later), so that the handler raises it at an ordinary step. Once a run was interrupted,
    the errors of finalizers it cut short (e.g. numba's compiler objects, freed half-built while
    the interrupt unwinds a first compile) are dropped: the command says "interrupted" in one
    line and nothing else. Anything else goes to the previous hook."""
    st = _state
    if isinstance(info.exc_value, KeyboardInterrupt) and st.requested is not None and st.redelivered < 3:
        signum, st.requested = st.requested, None
        st.redelivered += 1
        main = threading.main_thread().ident
        t = threading.Timer(0.05, signal.pthread_kill, (main, signum))
        t.daemon = True
        t.start()
        return
    if st.interrupted:
        return
    _previous_unraisable(info)


_previous_unraisable = sys.unraisablehook


def install(name: str = "voxeltto") -> Callable[[], None]:
    """Install the handler for SIGINT and SIGTERM in the starting phase; returns the undo.

    Outside the main thread (where signals cannot be caught) nothing is installed."""
    global _state
    _state = _State()
    _state.name = name
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    global _previous_unraisable
    old = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}
    if sys.unraisablehook is not _unraisable:
        _previous_unraisable = sys.unraisablehook
    old_hook, sys.unraisablehook = _previous_unraisable, _unraisable
    _state.phase = "starting"

    def undo() -> None:
        for s, h in old.items():
            signal.signal(s, h)
        sys.unraisablehook = old_hook
        _state.phase = "off"

    return undo


def ignore() -> None:
    """From now on Ctrl-C and SIGTERM do nothing (the command is over; the process is exiting)."""
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, signal.SIG_IGN)
    _state.phase = "off"


def running(name: str | None = None) -> None:
    """Leave the starting phase: from now on a signal raises ``KeyboardInterrupt``."""
    if name:
        _state.name = name
    if _state.phase == "starting":
        _state.phase = "running"


def handled() -> None:
    """The caller caught the interrupt and goes on on purpose (``refine --keep-partial`` writes what it
    has): the signal no longer counts as pending, and a further Ctrl-C interrupts again."""
    _state.requested = None


def requested() -> bool:
    """Whether Ctrl-C or SIGTERM arrived since :func:`install`."""
    return _state.requested is not None


@contextlib.contextmanager
def critical() -> Iterator[None]:
    """Hold Ctrl-C / SIGTERM until the block has finished; then raise it."""
    _state.depth += 1
    try:
        yield
    finally:
        _state.depth -= 1
    if _state.depth == 0 and _state.held is not None and _state.requested is None:
        signum, _state.held = _state.held, None
        _state.requested = signum
        raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def record_written(path: str | Path) -> None:
    """Note that ``path`` (an output folder or file) was written completely."""
    _state.written.append(Path(path))


def written() -> list[Path]:
    """What :func:`record_written` noted since :func:`install`, in order."""
    return list(_state.written)
