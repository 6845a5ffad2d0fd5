"""Entry point of the ``voxeltto`` console script."""

from __future__ import annotations

import argparse
import importlib
import sys

# Sub-command modules, in the order ``--help`` lists them.
COMMANDS = ["demo", "reconstruct", "render_cmd", "info", "export", "view", "train", "eval_cmd"]


class CLIError(Exception):
    """An error the user can fix; printed without a traceback, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    from voxeltto import __version__

    parser = argparse.ArgumentParser(
        prog="voxeltto",
        description="Photos (with or without cameras) -> voxel-aligned 3D Gaussian Splatting scene.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"voxeltto {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        mod = importlib.import_module(f"voxeltto.cli.{name}")
        p = mod.add_parser(sub)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 1
    try:
        return int(args._run(args) or 0)
    except (CLIError, ValueError, FileNotFoundError) as e:
        print(f"voxeltto {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    # run the imported module's main so `python -m` raises and catches the same CLIError class
    from voxeltto.cli.main import main as _main

    sys.exit(_main())
