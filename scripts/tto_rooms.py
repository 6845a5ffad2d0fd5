"""How much the tiny preset's TTO lowers the rotation error on unseen procedural rooms.

    .venv/bin/python scripts/tto_rooms.py --rooms 20 --draw 2026            # 20 random room seeds
    .venv/bin/python scripts/tto_rooms.py --seeds 1234 4321 --set lr=3e-2 lora_init=random train_A=true

Each room is the demo's setup (12 ray-cast frames at 56x84, frames 1, 4, 7, 10 held out, 8 inputs,
the bundled weights); the factor is the mean rotation error of the VFM's predicted cameras before
TTO over the one after it (first-camera alignment, as the demo reports). ``--set`` overrides
TTOConfig fields (``key=value``, parsed as Python literals where possible). Prints one line per
room, then the minimum, the geometric mean and how many rooms reach 3x. The depth-scale fit and
the refinement are skipped: they do not change the poses. ``--reconstruct`` also runs the demo's
posed reconstruction (TTO, scale fit, refinement, head, V renderer) and its geometry oracle on each
room and prints their test-view PSNR and depth AbsRel (the issue's 24 dB / 5 % targets).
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


def room_views(seed: int):
    """(8 input views with has_cameras, 4 test views) of procedural room ``seed``, as the demo."""
    scene = make_scene(seed, "room")
    views = render_views(scene, make_trajectory(scene, 12, "video", 56, 84, seed=seed))
    inp = views.select([i for i in range(12) if i not in (1, 4, 7, 10)])
    inp.meta = {**inp.meta, "has_cameras": True}
    return inp, views.select([1, 4, 7, 10])


def room_factor(model, inp, cfg) -> tuple[float, float]:
    """(rotation error before, after) in degrees."""
    res = run_tto(model.vfm, inp.images, inp.cameras, cfg=cfg)
    disable_lora(model.vfm)
    return float(res.history[0]["rot_err_deg"]), float(res.final_errors[0].mean())


def room_quality(backend, inp, test, steps: int) -> dict[str, float]:
    """Test-view PSNR / AbsRel of the posed reconstruction and of the geometry oracle."""
    from voxeltto.cli.demo import GroundTruthDepthBackend
    from voxeltto.pipeline import ReconstructOptions, evaluate_views, reconstruct

    opts = ReconstructOptions(preset="tiny", tto_steps=steps, progress=False)
    out = {}
    oracle = GroundTruthDepthBackend(backend.model, inp.depths).prepare(inp.cameras)
    for name, be in (("posed", backend), ("oracle", oracle)):
        m, _, _ = evaluate_views(reconstruct(inp, opts, backend=be), test)
        out[f"{name} PSNR"], out[f"{name} AbsRel"] = m["PSNR"], m["AbsRel"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", nargs="+", type=int, help="room seeds")
    ap.add_argument("--rooms", type=int, default=20, help="without --seeds: this many random seeds")
    ap.add_argument("--draw", type=int, default=2026, help="the random generator's seed for --rooms")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--weights", default=None, help="default: the bundled tiny weights")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="TTOConfig overrides")
    ap.add_argument("--reconstruct", action="store_true",
                    help="also the posed reconstruction and the geometry oracle: test-view PSNR / AbsRel")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = random.Random(args.draw)
    seeds = args.seeds or [rng.randrange(1, 2**31) for _ in range(args.rooms)]
    over = dict(kv.split("=", 1) for kv in args.set)
    backend = load_backend("tiny", args.weights, "cpu")
    model = backend.model
    cfg = model.cfg.tto.replace(steps=args.steps, progress=False, scale_fit="none", depth_refine=False,
                                **{k: _value(v) for k, v in over.items()})
    print(f"TTO: steps {cfg.steps}, lr {cfg.lr}, rank {cfg.rank}, lora_init {cfg.lora_init}, "
          f"train_A {cfg.train_A}")
    factors, quality = [], []
    for s in seeds:
        inp, test = room_views(s)
        before, after = room_factor(model, inp, cfg)
        factors.append(before / after)
        line = f"room {s}: {before:.2f} -> {after:.2f} deg (x{before / after:.2f})"
        if args.reconstruct:
            if over:
                raise SystemExit("--reconstruct uses the preset's TTO settings; drop --set")
            q = room_quality(backend, inp, test, args.steps)
            quality.append(q)
            line += "; " + ", ".join(f"{k} {v:.3f}" for k, v in q.items())
        print(line, flush=True)
    g = math.exp(sum(map(math.log, factors)) / len(factors))
    print(f"{len(factors)} rooms: min x{min(factors):.2f}, geometric mean x{g:.2f}, "
          f">= 3x on {sum(f >= 3 for f in factors)}/{len(factors)}")
    if quality:
        n = len(quality)
        for who in ("posed", "oracle"):
            psnr = sorted(q[f"{who} PSNR"] for q in quality)
            absrel = sorted(q[f"{who} AbsRel"] for q in quality)
            print(f"{who}: PSNR >= 24 on {sum(x >= 24 for x in psnr)}/{n} (median {psnr[n // 2]:.2f}), "
                  f"AbsRel <= 0.05 on {sum(x <= 0.05 for x in absrel)}/{n} (median {absrel[n // 2]:.3f})")


if __name__ == "__main__":
    main()
