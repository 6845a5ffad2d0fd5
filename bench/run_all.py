"""Run the per-stage benchmarks one after the other, each in its own process, with its defaults.

    .venv/bin/python bench/run_all.py                 # the quick set (make bench)
    .venv/bin/python bench/run_all.py --list          # what there is
    .venv/bin/python bench/run_all.py render tto      # just these
    .venv/bin/python bench/run_all.py --all           # every script (the long ones take hours on a CPU)

Each script prints its own table (BENCHMARKS.md names the command of each table); a failing script
is reported and the others still run; the exit status is 1 when any failed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
# minutes or less each on a 2-core CPU with their defaults
QUICK = ["render", "sparse", "head", "vfm", "tto", "tto_scale", "metrics", "data", "cli"]
# long runs (training steps, evaluation sweeps, 400-view sequences, refinement): hours on a CPU
LONG = ["train", "eval", "eval_dtu", "long", "long_quality", "refine", "filter3d", "no_tto_align",
        "render_tools", "render_simd"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", help="scripts to run (bench/<name>.py); default: the quick set")
    ap.add_argument("--all", action="store_true", help="every script, the long ones included")
    ap.add_argument("--list", action="store_true", help="list the scripts and exit")
    a = ap.parse_args(argv)
    known = sorted(p.stem for p in HERE.glob("*.py") if not p.stem.startswith("_") and p.stem != "run_all")
    if a.list:
        for name in known:
            print(f"{name:14s} {'quick' if name in QUICK else 'long'}")
        return 0
    names = a.names or (known if a.all else [n for n in QUICK if n in known])
    unknown = [n for n in names if n not in known]
    if unknown:
        print(f"unknown benchmark(s) {unknown}; see --list", file=sys.stderr)
        return 2
    failed = []
    for name in names:
        print(f"\n== bench/{name}.py ==", flush=True)
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, str(HERE / f"{name}.py")])
        print(f"== bench/{name}.py: {'ok' if r.returncode == 0 else f'exit {r.returncode}'} in "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
        if r.returncode != 0:
            failed.append(name)
    if failed:
        print(f"\nfailed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
