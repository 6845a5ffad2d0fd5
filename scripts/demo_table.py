"""The model card's demo table from ``voxeltto demo`` outputs (docs/demo_weights.md, "Demo metrics").

    for s in 1234 4321 777 2468 97531; do
      voxeltto demo --seed $s --out runs/card/trained_$s --quiet
      voxeltto demo --seed $s --weights random --out runs/card/untrained_$s --quiet
    done
    .venv/bin/python scripts/demo_table.py runs/card/trained_* runs/card/untrained_*

Reads each folder's ``demo_summary.json`` and prints one markdown row per (seed, run, weights),
the seeds in the order given, trained before untrained.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _f(x, nd=3) -> str:
    return "-" if x is None else f"{x:.{nd}f}" if abs(x) < 100 else f"{x:.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+", type=Path)
    args = ap.parse_args()
    table: dict[int, dict[bool, dict]] = {}
    for folder in args.folders:
        s = json.loads((folder / "demo_summary.json").read_text())
        table.setdefault(s["seed"], {})[bool(s["trained_weights"])] = s
    print("| seed | run | weights | test PSNR | test SSIM | test AbsRel | rot err before -> after (x) "
          "| demo s |")
    print("|---|---|---|---|---|---|---|---|")
    for seed, by_weights in table.items():
        first = True
        for trained in (True, False):
            s = by_weights.get(trained)
            if s is None:
                continue
            for r in s["rows"]:
                if r["run"] == "geometry oracle" and not trained:
                    continue  # the same true depth either way
                rb, ra = r["rot err before (deg)"], r["rot err after (deg)"]
                rot = "-" if rb is None or r["run"] == "geometry oracle" else \
                    f"{_f(rb, 1)} -> {_f(ra, 2)} ({rb / ra:.2f}x)"
                weights = "either" if r["run"] == "geometry oracle" else "trained" if trained else "untrained"
                print(f"| {seed if first else ''} | {r['run']} | {weights} | {_f(r['test PSNR'], 2)} "
                      f"| {_f(r['test SSIM'])} | {_f(r['test AbsRel'])} | {rot} "
                      f"| {_f(s['total_s'], 0) if r['run'] == 'unposed' else ''} |")
                first = False


if __name__ == "__main__":
    main()
