"""``python -m voxeltto.train CONFIG [key=value ...]`` (also ``torchrun ... -m voxeltto.train``):
the ``voxeltto train`` command, with the CLI's error handling (an entry point: the layer contract
counts this module as part of the CLI)."""

from __future__ import annotations

import sys

from voxeltto.cli.main import main as cli_main


def main(argv: list[str] | None = None) -> int:
    return cli_main(["train", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
