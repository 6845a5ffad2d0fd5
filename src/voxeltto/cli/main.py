"""Entry point of the ``voxeltto`` console script, and its one top-level error handler.

What the user sees when a command does not finish:

* a mistake the user can fix (:class:`voxeltto.core.errors.UserError`): one line
  ``voxeltto CMD: error: ...`` on stderr, naming the flag of the parameter the message names
  (``UserError.param``), exit code 2;
* Ctrl-C or SIGTERM, at any moment (:mod:`voxeltto.core.interrupts`, installed before the
  sub-commands import torch): one line ``voxeltto CMD: interrupted, nothing written``, exit code
  130 (outputs are staged and swapped in as a whole, so an interrupted run leaves the previous
  ones); when the output had already been swapped in, ``interrupted after writing OUT``, exit 0;
* anything else is a bug, a plain ``ValueError`` included (voxeltto's own checks of its
  internal state): the traceback, then a line asking to report it, exit code 1.

Warnings (:class:`voxeltto.core.errors.VoxelTTOWarning`, the library's one route) are printed as
``warning: ...`` lines on stderr, every time.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys
import traceback
import warnings

from voxeltto.core import interrupts
from voxeltto.core.errors import UserError, VoxelTTOWarning

# Sub-command modules, in the order ``--help`` lists them.
COMMANDS = ["demo", "reconstruct", "refine_cmd", "render_cmd", "info", "export", "view", "train", "eval_cmd"]

EXIT_USER, EXIT_BUG, EXIT_INTERRUPTED = 2, 1, 130
# an OSError with one of these that no command turned into a message of its own: a full disk, a
# quota, a read-only file system (a one-line error, exit 2, like a command's own)
_DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)


def build_parser() -> argparse.ArgumentParser:
    from voxeltto import __version__

    parser = argparse.ArgumentParser(
        prog="voxeltto",
        description="Photos (with or without cameras) -> voxel-aligned 3D Gaussian Splatting scene.",
        epilog="exit codes: 0 done, 2 a mistake in the command or its inputs (one-line message), "
               "130 interrupted (nothing written), 1 an internal error (please report it).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"voxeltto {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        mod = importlib.import_module(f"voxeltto.cli.{name}")
        p = mod.add_parser(sub)
        p.set_defaults(_run=mod.run, _parser=p, _interrupted=getattr(mod, "INTERRUPTED", "nothing written"))
    return parser


def is_user_error(e: BaseException) -> bool:
    """True for the errors the CLI reports as one line (exit 2): :class:`UserError` only; a plain
    ``ValueError`` from voxeltto is an internal check, i.e. a bug (traceback, exit 1)."""
    return isinstance(e, UserError)


def user_message(e: UserError, command: argparse.ArgumentParser | None) -> str:
    """The one line of a user error: its message, then its remedy as this command's flag (a
    remedy through a parameter the command has no flag for is left out)."""
    text = e.message if e.param else str(e)
    if e.param and command is not None:
        flag = "--" + e.param.replace("_", "-")
        action = next((a for a in command._actions if flag in a.option_strings), None)
        if action is not None and e.value is None:
            text += f" ({flag})"
        elif action is not None:
            arg = "" if action.nargs == 0 else f" {e.value}"
            text += f"; pass {flag}{arg}" + (f" {e.why}" if e.why else "")
    return " ".join(text.split()) or type(e).__name__


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings as the CLI prints them: ``warning: <message>`` (voxeltto's) on stderr."""
    if issubclass(category, VoxelTTOWarning):
        print(f"warning: {message}", file=sys.stderr)
    else:
        _default_showwarning(message, category, filename, lineno, file, line)


_default_showwarning = warnings.showwarning


def _command_name(argv: list[str]) -> str:
    cmd = next((a for a in argv if not a.startswith("-")), None)
    names = {"render_cmd": "render", "eval_cmd": "eval", "refine_cmd": "refine"}
    known = {names.get(c, c) for c in COMMANDS}
    return f"voxeltto {cmd}" if cmd in known else "voxeltto"


def main(argv: list[str] | None = None) -> int:
    """Run one command; ``argv`` None: the process's own arguments (the console script)."""
    process = argv is None
    argv = sys.argv[1:] if argv is None else list(argv)
    restore = interrupts.install(_command_name(argv))  # before the sub-commands import torch
    try:
        rc = _main(argv)
    finally:
        # the console script's process only exits now: a Ctrl-C while the interpreter shuts torch
        # down would end it by the signal (exit -2) after its result was printed; a caller in
        # process gets its handlers back
        interrupts.ignore() if process else restore()
    if process and interrupts.requested():
        # CPython ends a process by SIGINT (exit -2) at shutdown when a KeyboardInterrupt ever left
        # a C-level run of Python code (inside a library), even one caught later: the clean-up
        # has run, so exit with the code reported
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    return rc


def _interrupted(name: str, what: str) -> int:
    """The one line of an interrupted command; exit 0 when its output was written in full."""
    done = interrupts.written()
    if done:
        print(f"\n{name}: interrupted after writing {', '.join(map(str, done))}", file=sys.stderr)
        return 0
    print(f"\n{name}: interrupted, {what}", file=sys.stderr)
    return EXIT_INTERRUPTED


def _main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 1
    name = f"voxeltto {args.command}"
    command = getattr(args, "_parser", None)
    try:
        interrupts.running(name)
        with warnings.catch_warnings():
            warnings.simplefilter("always", VoxelTTOWarning)
            warnings.showwarning = _show_warning
            return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return _interrupted(name, args._interrupted)
    except Exception as e:
        if interrupts.requested():  # an error the interrupt provoked inside a library
            return _interrupted(name, args._interrupted)
        if is_user_error(e):
            print(f"{name}: error: {user_message(e, command)}", file=sys.stderr)
            return EXIT_USER
        if isinstance(e, OSError) and e.errno in _DISK_ERRNOS:  # the disk's state, not a bug
            from voxeltto.io.outdir import write_failed

            print(f"{name}: error: {write_failed(e.filename or 'a file', e)}", file=sys.stderr)
            return EXIT_USER
        traceback.print_exc()
        print(f"{name}: internal error ({type(e).__name__}): this is a bug in voxeltto, not in your input; "
              "please report it on the project's issue tracker with the command line and the traceback "
              "above", file=sys.stderr)
        return EXIT_BUG


if __name__ == "__main__":
    # run the imported module's main so `python -m` raises and catches the same error classes
    from voxeltto.cli.main import main as _main

    sys.exit(_main())
