"""How much the tiny preset's TTO lowers the rotation error on unseen procedural rooms.

    .venv/bin/python scripts/tto_rooms.py --rooms 20 --draw 2026            # 20 random room seeds
    .venv/bin/python scripts/tto_rooms.py --seeds 1234 4321 --set lr=3e-2 lora_init=random train_A=true

Each room is the demo's setup (12 ray-cast frames at 56x84, frames 1, 4, 7, 10 held out, 8 inputs,
the bundled weights); the factor is the mean rotation error of the VFM's predicted cameras before
TTO over the one after it (first-camera alignment, as the demo reports). ``--set`` overrides
TTOConfig fields (``key=value``, parsed as Python literals where possible). Prints one line per
room, then the minimum, the geometric mean and how many rooms reach 3x. The depth-scale fit and
the refinement are skipped: they do not change the poses.
"""

from __future__ import annotations

import argparse
import ast
import math
import random

import torch

from voxeltto.data.procedural import make_scene, make_trajectory, render_views
from voxeltto.pipeline import load_backend
from voxeltto.tto import run_tto
from voxeltto.vfm.lora import disable_lora


def _value(text: str):
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def room_factor(model, seed: int, cfg) -> tuple[float, float]:
    """(rotation error before, after) in degrees for procedural room ``seed``."""
    scene = make_scene(seed, "room")
    views = render_views(scene, make_trajectory(scene, 12, "video", 56, 84, seed=seed))
    inp = views.select([i for i in range(12) if i not in (1, 4, 7, 10)])
    res = run_tto(model.vfm, inp.images, inp.cameras, cfg=cfg)
    disable_lora(model.vfm)
    return float(res.history[0]["rot_err_deg"]), float(res.final_errors[0].mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", nargs="+", type=int, help="room seeds")
    ap.add_argument("--rooms", type=int, default=20, help="without --seeds: this many random seeds")
    ap.add_argument("--draw", type=int, default=2026, help="the random generator's seed for --rooms")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--weights", default=None, help="default: the bundled tiny weights")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="TTOConfig overrides")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = random.Random(args.draw)
    seeds = args.seeds or [rng.randrange(1, 2**31) for _ in range(args.rooms)]
    over = dict(kv.split("=", 1) for kv in args.set)
    model = load_backend("tiny", args.weights, "cpu").model
    cfg = model.cfg.tto.replace(steps=args.steps, progress=False, scale_fit="none", depth_refine=False,
                                **{k: _value(v) for k, v in over.items()})
    print(f"TTO: steps {cfg.steps}, lr {cfg.lr}, rank {cfg.rank}, lora_init {cfg.lora_init}, "
          f"train_A {cfg.train_A}")
    factors = []
    for s in seeds:
        before, after = room_factor(model, s, cfg)
        factors.append(before / after)
        print(f"room {s}: {before:.2f} -> {after:.2f} deg (x{before / after:.2f})", flush=True)
    g = math.exp(sum(map(math.log, factors)) / len(factors))
    print(f"{len(factors)} rooms: min x{min(factors):.2f}, geometric mean x{g:.2f}, "
          f">= 3x on {sum(f >= 3 for f in factors)}/{len(factors)}")


if __name__ == "__main__":
    main()
