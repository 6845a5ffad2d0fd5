"""Is the CLI's behaviour unchanged between two source trees? (issue 20's refactor check)

    git worktree add -f /tmp/base <rev>
    .venv/bin/python scripts/check_cli_identical.py --base /tmp/base/src --new src --work /tmp/cli_check

Runs the same commands with ``PYTHONPATH`` set to each tree's ``src``: ``voxeltto demo`` (the demo's
procedural scene, unposed, posed + TTO, geometry oracle), then on the demo's input frames written
as image files (by the *base* tree, so both sides read the same bytes) ``reconstruct`` unposed and
posed (``transforms.json``), ``render``, ``export`` in every format, ``info``, and a few commands
that must fail (exit code and message compared). For each command it compares the exit code,
stdout, stderr and every file written, byte for byte, after masking what differs from run to run
by nature: wall times (``timings_s``, ``total_s``, ``time (s)`` in JSON; "12.3 s" in text and HTML)
and the temporary folder names. Prints one line per command and exits 1 on any difference.
"""

from __future__ import annotations

import argparse
import difflib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

TIME_KEYS = {"timings_s", "total_s", "time (s)", "write"}
NUM_S = re.compile(r"\d+(\.\d+)?( ?s\b|</td>)")
TQDM = re.compile(r"\d+%\|")  # a progress-bar refresh: how many there are depends on the speed
LAST_CELL = re.compile(r"\| [0-9.]+ \|$", re.M)  # the demo table's last column is its wall time
STAGE_TIMES = re.compile(r"^(  [^:\n]+: ).*\btotal\b.*$", re.M)  # the demo's "time per stage" lines
# commands that must fail: exit code compared; a changed message is shown, not counted (issue 20
# rewords library messages to name parameters)
ERROR_CASES = {"bad preset", "missing images", "bad cameras", "bad scene"}

MAKE_INPUTS = r"""
import json, sys
from pathlib import Path
import numpy as np
from PIL import Image
from voxeltto.data import make_scene, make_trajectory, render_views
out = Path(sys.argv[1]); (out / "images").mkdir(parents=True)
scene = make_scene(1234)
cams = make_trajectory(scene, 8, "video", 56, 84, seed=1234)
views = render_views(scene, cams)
frames = []
for i in range(len(views)):
    name = f"frame_{i:02d}.png"
    img = (views.images[i].permute(1, 2, 0).clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
    Image.fromarray(img).save(out / "images" / name)
    c2w = np.linalg.inv(views.cameras.w2c[i].double().numpy())
    c2w[:3, 1:3] *= -1  # OpenCV -> OpenGL (nerfstudio)
    K = views.cameras.K[i].double().numpy()
    frames.append({"file_path": f"images/{name}", "transform_matrix": c2w.tolist(),
                   "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "w": 84, "h": 56})
(out / "transforms.json").write_text(json.dumps({"frames": frames}, indent=1))
"""


def commands(inp: Path) -> list[tuple[str, list[str]]]:
    img = str(inp / "images")
    tj = str(inp / "transforms.json")
    return [
        ("demo", ["demo", "--out", "{out}/demo", "--quiet"]),
        ("reconstruct unposed", ["reconstruct", "--images", img, "--out", "{out}/unposed"]),
        ("reconstruct posed", ["reconstruct", "--images", img, "--cameras", tj, "--tto-steps", "5",
                               "--out", "{out}/posed"]),
        ("reconstruct cameras.json", ["reconstruct", "--images", img, "--cameras", "{out}/posed/cameras.json",
                                      "--tto-steps", "3", "--quiet", "--out", "{out}/cj"]),
        ("reconstruct R, max-views", ["reconstruct", "--images", img, "--renderer", "R", "--max-views", "4",
                                      "--quiet", "--no-report", "--out", "{out}/r4"]),
        ("render", ["render", "--scene", "{out}/posed", "--trajectory", "orbit", "--frames", "3",
                    "--out", "{out}/fly"]),
        *[(f"export {f}", ["export", "--scene", "{out}/posed", "--format", f, "--out", f"{{out}}/export_{f}"])
          for f in ("ply", "splat", "colmap", "glb-points")],
        ("info", ["info", "--preset", "tiny"]),
        ("bad preset", ["reconstruct", "--images", img, "--preset", "nope", "--out", "{out}/bad1"]),
        ("missing images", ["reconstruct", "--images", "{out}/none", "--out", "{out}/bad2"]),
        ("bad cameras", ["reconstruct", "--images", img, "--cameras", img, "--out", "{out}/bad3"]),
        ("bad scene", ["render", "--scene", "{out}/none", "--out", "{out}/bad4"]),
    ]


def mask_json(x):
    if isinstance(x, dict):
        return {k: ("<time>" if k in TIME_KEYS else mask_json(v)) for k, v in x.items()}
    if isinstance(x, list):
        return [mask_json(v) for v in x]
    return x


def normalise(data: bytes, name: str, root: str) -> bytes:
    if name.endswith(".json"):
        try:
            text = json.dumps(mask_json(json.loads(data)), indent=1, sort_keys=True)
            return text.replace(root, "<out>").encode()
        except ValueError:
            pass
    if name.endswith((".html", ".md", ".txt", ".log")) or name in ("stdout", "stderr"):
        text = data.decode("utf-8", "replace").replace(root, "<out>")
        # progress bars and the blank lines tqdm leaves (as wide as the last bar) depend on the speed
        text = "\n".join(seg.rstrip() for seg in re.split(r"[\r\n]", text) if not TQDM.search(seg))
        text = STAGE_TIMES.sub(r"\1<t>", text)
        return LAST_CELL.sub("| <t> |", NUM_S.sub(r"<t>\2", text)).encode()
    return data


def run_tree(src: str, work: Path, inp: Path) -> dict[str, dict[str, bytes]]:
    out = work
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    env = dict(os.environ, PYTHONPATH=str(Path(src).resolve()), PYTHONHASHSEED="0")
    results = {}
    for label, argv in commands(inp):
        argv = [a.replace("{out}", str(out)) for a in argv]
        before = {p for p in out.rglob("*") if p.is_file()}
        r = subprocess.run([sys.executable, "-m", "voxeltto.cli.main", *argv], env=env, capture_output=True)
        files = {"rc": str(r.returncode).encode(), "stdout": r.stdout, "stderr": r.stderr}
        for p in sorted(out.rglob("*")):
            if p.is_file() and p not in before:
                files[str(p.relative_to(out))] = p.read_bytes()
        results[label] = {k: normalise(v, k.rsplit("/", 1)[-1], str(out)) for k, v in files.items()}
        print(f"  [{Path(src).parent.name}] {label}: rc {r.returncode}, {len(files) - 3} files", flush=True)
    return results


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="src folder of the reference tree")
    ap.add_argument("--new", default="src", help="src folder of the tree under test (default: src)")
    ap.add_argument("--work", default="/tmp/cli_check", help="scratch folder")
    a = ap.parse_args()
    work = Path(a.work)
    inp = work / "inputs"
    if inp.exists():
        shutil.rmtree(inp)
    env = dict(os.environ, PYTHONPATH=str(Path(a.base).resolve()))
    subprocess.run([sys.executable, "-c", MAKE_INPUTS, str(inp)], env=env, check=True)
    base = run_tree(a.base, work / "out", inp)
    new = run_tree(a.new, work / "out", inp)  # same folder name: paths inside outputs agree
    bad = 0
    for label in base:
        b, n = base[label], new[label]
        diffs = sorted(k for k in set(b) | set(n) if b.get(k) != n.get(k))
        counted = [k for k in diffs if label not in ERROR_CASES or k not in ("stdout", "stderr")]
        tag = "SAME" if not diffs else "DIFF" if counted else "MSG "
        print(f"{tag}  {label}  ({len(b)} items compared)")
        for k in diffs[:8]:
            bad += k in counted
            what = "missing in new" if k not in n else "missing in base" if k not in b else "differs"
            print(f"      {k}: {what}")
            textual = k in ("stdout", "stderr", "rc") or k.endswith((".json", ".md", ".html"))
            if k in b and k in n and textual:
                old, new_ = (x[k].decode(errors="replace").splitlines() for x in (b, n))
                for line in list(difflib.unified_diff(old, new_, lineterm=""))[:12]:
                    print("        " + line)
    print("CLI IDENTICAL" if not bad else f"CLI DIFFERS in {bad} items")
    return 0 if not bad else 1


if __name__ == "__main__":
    sys.exit(main())
