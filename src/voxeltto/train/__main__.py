"""``python -m voxeltto.train CONFIG [key=value ...]`` (also ``torchrun ... -m voxeltto.train``):
the ``voxeltto train`` sub-command without the rest of the CLI."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    from voxeltto.cli import train as cli_train

    parser = argparse.ArgumentParser(prog="python -m voxeltto.train")
    sub = parser.add_subparsers(dest="command")
    cli_train.add_parser(sub)
    args = parser.parse_args(["train", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(cli_train.run(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        print(f"voxeltto train: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
