"""The ``voxeltto`` command line. Each sub-command lives in its own module with
``add_parser(subparsers)`` and ``run(args) -> int``; :mod:`voxeltto.cli.main` lists them."""
