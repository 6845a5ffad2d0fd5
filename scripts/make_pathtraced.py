"""Make the held-out path-traced evaluation set (Mitsuba 3): :mod:`voxeltto.data.pathtraced`.

    .venv/bin/python scripts/make_pathtraced.py --out data/pathtraced        # the default set
    .venv/bin/python scripts/make_pathtraced.py --check                      # camera-convention self check

docs/pathtraced.md describes the scenes, the conventions and the layout.
"""

from __future__ import annotations

import sys

from voxeltto.data.pathtraced import main

if __name__ == "__main__":
    sys.exit(main(description=__doc__.split("\n\n")[0]))
