"""The toggle ablation of issue 18: what each of this project's additions to the paper's route does.

    .venv/bin/python scripts/paper_toggles.py --scenes 21 --out runs/paper_toggles   # 7 per kind
    .venv/bin/python scripts/paper_toggles.py --scenes 3 --toggles lift scale_fit --no-from-paper

Every row reconstructs the same procedural scenes through the library API
(:func:`voxeltto.pipeline.reconstruct` with the given cameras, then
:func:`voxeltto.pipeline.evaluate_views` on the held-out views) with the bundled ``tiny`` weights;
only the model's TTO config differs between rows, set as model overrides
(``voxeltto.pipeline.load_backend(..., overrides=["tto.<field>=<value>", ...])``).

Scenes: seeds ``--first-seed`` .. ``--first-seed + n - 1`` (default 900000..), kinds cycled room,
object, outdoor, so 21 scenes are 7 of each kind. Training never used these seeds: the tiny
weights' clip seeds are drawn by ``voxeltto.train.data.clip_plan`` from (data.seed, step), and
:func:`training_seed_collisions` lists every one of them for the runs of
``scripts/train_demo_weights.sh`` (the script refuses to run on a collision). Each scene: 12 ray-cast
frames at 56x84 on a ``video`` trajectory, frames 1, 4, 7, 10 held out, the other 8 the posed input
(the demo's setup).

Rows: ``default`` (the tiny preset's TTO config, all our choices), ``paper`` (the preset with
:data:`voxeltto.tto.config.PAPER_CHOICES`), one row per toggle flipped from the default
(``default -X``: the toggle set to the other of its two values) and, unless ``--no-from-paper``,
one per toggle flipped from the paper route where that makes sense (``paper +X``). Columns: the
mean rotation (deg) and translation (scene units) errors of the TTO-adapted predicted cameras
against the given ones (first-camera alignment, ``summary["tto"]``), the held-out views' PSNR
and depth AbsRel, means over all scenes and per kind. Writes ``toggles.md`` and ``toggles.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
import warnings
from dataclasses import dataclass, field
from datetime import date
from pathlib import Path
from typing import Any

import torch

KINDS = ("room", "object", "outdoor")
HELD_OUT = (1, 4, 7, 10)
FIRST_SEED = 900000


@dataclass(frozen=True)
class Toggle:
    """One of our additions as a switch between two TTOConfig settings: ``ours`` and the paper's."""

    name: str
    what: str
    ours: dict[str, Any]
    paper: dict[str, Any]
    from_paper: bool = False  # a "paper +X" row is run (where it makes sense and the time allows)
    extra: bool = False  # not in the default list of toggles (``--toggles`` names it)


TOGGLES: tuple[Toggle, ...] = (
    Toggle("lift", "lift with the given cameras (ours) vs the adapted predicted ones (paper)",
           {"lift_cameras": "given"}, {"lift_cameras": "predicted"}, from_paper=True),
    Toggle("scale_fit", "cross-view colour depth-scale fit rgb (ours) vs none (paper)",
           {"scale_fit": "rgb"}, {"scale_fit": "none"}, from_paper=True),
    Toggle("per_view_scale", "per-view scale factors on top of the fit (ours) vs none",
           {"scale_per_view": True}, {"scale_per_view": False}),
    Toggle("depth_refine", "photometric per-pixel depth refinement (ours, tiny preset) vs none",
           {"depth_refine": True}, {"depth_refine": False}, from_paper=True),
    Toggle("free_space", "free-space filter of the lift (ours, opt-in) vs none",
           {"free_space": True}, {"free_space": False}),
    Toggle("keep_best", "keep the lowest-loss adapters (ours) vs the last ones (paper)",
           {"keep_best": True}, {"keep_best": False}),
    Toggle("rot_loss",
           "geodesic angle rotation loss (ours, tiny preset) vs chordal 3 - tr (paper, library default)",
           {"rot_loss": "angle"}, {"rot_loss": "chordal"}),
    Toggle("lora_init", "gradient LoRA init, A fixed (ours, tiny preset) vs random A, A trained (paper)",
           {"lora_init": "gradient", "train_A": False}, {"lora_init": "random", "train_A": True},
           from_paper=True),
    Toggle("trans_target", "camera centres (ours) vs w2c translations (paper) in L_trans",
           {"trans_target": "centres"}, {"trans_target": "translations"}),
    Toggle("w_t", "translation weight 0.03 (ours, tiny preset) vs 1 (the paper's L_rot + L_trans)",
           {"w_t": 0.03}, {"w_t": 1.0}, extra=True),
    Toggle("beta_t", "SmoothL1 beta of L_trans 0.1 (ours) vs 1 (paper's SmoothL1)",
           {"beta_t": 0.1}, {"beta_t": 1.0}, extra=True),
    Toggle("intrinsics", "L_K on normalised intrinsics, beta 0.01 (ours) vs raw pixels, beta 1 (paper)",
           {"intrinsics_units": "normalised", "beta_K": 0.01}, {"intrinsics_units": "pixels", "beta_K": 1.0}),
    Toggle("lora_layers", "alternating-attention blocks (ours) vs the paper's placement (one more block)",
           {"lora_layers": "alternating"}, {"lora_layers": "paper"}),
)
TOGGLE_NAMES = tuple(t.name for t in TOGGLES)
DEFAULT_TOGGLES = tuple(t.name for t in TOGGLES if not t.extra)


@dataclass
class Row:
    """A table row: a name and the TTOConfig fields it sets on the preset's config."""

    name: str
    fields: dict[str, Any]
    base: str  # "default" or "paper"
    toggle: str | None = None


@dataclass
class SceneCase:
    seed: int
    kind: str
    inputs: Any = field(repr=False)
    test: Any = field(repr=False)


def training_seed_collisions(seeds: list[int]) -> list[int]:
    """The ``seeds`` that a clip of the bundled tiny weights' training used (``scripts/
    train_demo_weights.sh``: tiny-vfm.yaml with data.seed 0 for 1200 steps and data.seed 1 for 1400,
    tiny-vfm-rooms.yaml with data.seed 2 for 5000, tiny-vfm-112.yaml with data.seed 3 for 2000;
    tiny-demo-head.yaml with data.seed 0 for 500 and 4 for 700; their validation clips too)."""
    from voxeltto.train.config import TrainConfig
    from voxeltto.train.data import clip_plan, val_plan

    root = Path(__file__).resolve().parents[1] / "configs"
    used: set[int] = set()
    for cfg_file, seed, steps in (("tiny-vfm.yaml", 0, 1200), ("tiny-vfm.yaml", 1, 1400),
                                  ("tiny-vfm-rooms.yaml", 2, 5000), ("tiny-vfm-112.yaml", 3, 2000),
                                  ("tiny-demo-head.yaml", 0, 500), ("tiny-demo-head.yaml", 4, 700)):
        data = TrainConfig.load(root / cfg_file).data.replace(seed=seed)
        for s in range(steps):
            used.update(c.seed for c in clip_plan(data, s))
        used.update(c.seed for c in val_plan(data))
    return sorted(set(seeds) & used)


def make_cases(seeds: list[int], kinds: list[str]) -> list[SceneCase]:
    """The posed input (8 views, ``has_cameras``) and the 4 held-out views of each scene."""
    from voxeltto.data.procedural import make_scene, make_trajectory, render_views

    out = []
    for seed, kind in zip(seeds, kinds, strict=True):
        scene = make_scene(seed, kind)
        views = render_views(scene, make_trajectory(scene, 12, "video", 56, 84, seed=seed))
        inp = views.select([i for i in range(12) if i not in HELD_OUT])
        inp.meta = {**inp.meta, "has_cameras": True}
        out.append(SceneCase(seed, kind, inp, views.select(list(HELD_OUT))))
    return out


def plan_rows(base_tto, toggles: list[str], from_paper: bool = True) -> list[Row]:
    """default, paper, ``default -X`` for every toggle X, then ``paper +X`` where it makes sense."""
    from voxeltto.tto.config import PAPER_CHOICES

    by_name = {t.name: t for t in TOGGLES}
    unknown = [n for n in toggles if n not in by_name]
    if unknown:
        raise SystemExit(f"unknown toggles {unknown}; known: {', '.join(TOGGLE_NAMES)}")
    rows = [Row("default", {}, "default"), Row("paper", dict(PAPER_CHOICES), "paper")]
    for n in toggles:
        t = by_name[n]
        is_ours = all(getattr(base_tto, k) == v for k, v in t.ours.items())
        flip = t.paper if is_ours else t.ours
        sign = "-" if is_ours else "+"
        rows.append(Row(f"default {sign}{n}", dict(flip), "default", n))
    if from_paper:
        for n in toggles:
            t = by_name[n]
            if t.from_paper:
                rows.append(Row(f"paper +{n}", {**PAPER_CHOICES, **t.ours}, "paper", n))
    return rows


def _override(k: str, v: Any) -> str:
    text = {True: "true", False: "false"}.get(v, v) if isinstance(v, bool) else v
    return f"tto.{k}={text}"


def _finite_mean(xs: list[float]) -> float | None:
    xs = [x for x in xs if isinstance(x, int | float) and math.isfinite(x)]
    return sum(xs) / len(xs) if xs else None


def measure(rows: list[Row], cases: list[SceneCase], *, weights: str | None = None, steps: int = 20,
            log=None) -> dict[str, Any]:
    """Every row on every scene; per-scene metrics and their means (all, per kind)."""
    from voxeltto.pipeline import ReconstructOptions, evaluate_views, load_backend, reconstruct

    opts = ReconstructOptions(preset="tiny", weights=weights, tto_steps=steps, progress=False)
    out_rows = []
    for row in rows:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            backend = load_backend("tiny", weights, "cpu",
                                   overrides=[_override(k, v) for k, v in row.fields.items()])
        per_scene = []
        for c in cases:
            rec_m: dict[str, Any] = {"seed": c.seed, "kind": c.kind}
            try:
                rec = reconstruct(c.inputs, opts, backend=backend)
                m, _, _ = evaluate_views(rec, c.test)
                tto = rec.summary["tto"]
                rec_m.update(rot_before=tto["rot_err_deg"]["before"], rot=tto["rot_err_deg"]["after"],
                             trans_before=tto["trans_err"]["before"], trans=tto["trans_err"]["after"],
                             psnr=m["PSNR"], abs_rel=m.get("AbsRel"))
            except Exception as e:  # a failure is a result: recorded, shown as n/a
                rec_m["error"] = f"{type(e).__name__}: {e}"
            per_scene.append(rec_m)
        cfg = getattr(backend, "tto", None) or backend.model.cfg.tto  # the TTO settings that ran
        means = {"all": _means(per_scene)}
        for k in KINDS:
            sub = [r for r in per_scene if r["kind"] == k]
            if sub:
                means[k] = _means(sub)
        out_rows.append({"name": row.name, "base": row.base, "toggle": row.toggle, "fields": row.fields,
                         "tto_config": cfg.to_dict(), "means": means, "per_scene": per_scene,
                         "errors": sum("error" in r for r in per_scene),
                         "seconds": time.perf_counter() - t0})
        if log is not None:
            a = means["all"]
            log(f"{row.name}: rot {_fmt(a['rot'], 3)} deg, trans {_fmt(a['trans'], 4)}, PSNR "
                f"{_fmt(a['psnr'], 2)}, AbsRel {_fmt(a['abs_rel'], 4)} ({time.perf_counter() - t0:.0f} s)")
    return {"rows": out_rows, "scenes": [{"seed": c.seed, "kind": c.kind} for c in cases], "steps": steps}


def _means(per_scene: list[dict]) -> dict[str, float | None]:
    return {k: _finite_mean([r.get(k) for r in per_scene])
            for k in ("rot_before", "rot", "trans_before", "trans", "psnr", "abs_rel")}


def _jsonable(x: Any) -> Any:
    """NaN / inf -> None (JSON has neither)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    return x


def _fmt(v: float | None, d: int) -> str:
    return "n/a" if v is None else f"{v:.{d}f}"


def markdown(result: dict[str, Any], command: str | None = None) -> str:
    """Rows x (all-scene means, then per-kind PSNR / AbsRel / rot); deltas against ``default``."""
    rows = result["rows"]
    kinds = [k for k in KINDS if any(k in r["means"] for r in rows)]
    ref = next((r for r in rows if r["name"] == "default"), rows[0])["means"]["all"]
    head = ("| row | rot (°) ↓ | trans ↓ | test PSNR ↑ | ΔPSNR | test AbsRel ↓ | ΔAbsRel | "
            + " | ".join(f"{k} rot / PSNR / AbsRel" for k in kinds) + " | fails |")
    lines = [head, "|---|" + "---:|" * (6 + len(kinds)) + "---:|"]
    for r in rows:
        a = r["means"]["all"]
        dp = None if a["psnr"] is None or ref["psnr"] is None else a["psnr"] - ref["psnr"]
        da = None if a["abs_rel"] is None or ref["abs_rel"] is None else a["abs_rel"] - ref["abs_rel"]
        cells = [_fmt(a["rot"], 2), _fmt(a["trans"], 4), _fmt(a["psnr"], 2),
                 "" if dp is None else f"{dp:+.2f}", _fmt(a["abs_rel"], 4),
                 "" if da is None else f"{da:+.4f}"]
        for k in kinds:
            m = r["means"].get(k)
            cells.append("n/a" if m is None else
                         f"{_fmt(m['rot'], 2)} / {_fmt(m['psnr'], 2)} / {_fmt(m['abs_rel'], 3)}")
        lines.append(f"| {r['name']} | " + " | ".join(cells) + f" | {r['errors']} |")
    before = ref.get("rot_before"), ref.get("trans_before")
    n = len(result["scenes"])
    counts = ", ".join(f"{sum(s['kind'] == k for s in result['scenes'])} {k}" for k in kinds)
    lines += ["", f"{n} scenes ({counts});"
              f" seeds {result['scenes'][0]['seed']}..{result['scenes'][-1]['seed']};"
              f" {result['steps']} TTO steps. "
              f"Without TTO (the frozen VFM's cameras, first-camera alignment): rot {_fmt(before[0], 2)}°, "
              f"trans {_fmt(before[1], 4)}. Poses: the adapted predicted cameras vs the given ones "
              "(first-camera alignment). Test views: 4 held-out frames, V renderer."]
    if command:
        lines += ["", f"Command: `{command}`"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=21, help="number of scenes, kinds cycled (default 21)")
    ap.add_argument("--first-seed", type=int, default=FIRST_SEED,
                    help=f"first scene seed (default {FIRST_SEED})")
    ap.add_argument("--toggles", nargs="+", default=list(DEFAULT_TOGGLES), choices=TOGGLE_NAMES,
                    help="toggles to flip (default: all but beta_t)")
    ap.add_argument("--no-from-paper", action="store_true", help="no 'paper +X' rows")
    ap.add_argument("--steps", type=int, default=20, help="TTO steps (default 20)")
    ap.add_argument("--weights", default=None, help="default: the bundled tiny weights")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--out", required=True, help="folder for toggles.md / toggles.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    seeds = list(range(args.first_seed, args.first_seed + args.scenes))
    kinds = [KINDS[i % 3] for i in range(len(seeds))]
    clash = training_seed_collisions(seeds)
    if clash:
        raise SystemExit(f"seeds {clash[:5]} were training clips; pick another --first-seed")
    from voxeltto.pipeline import load_backend

    rows = plan_rows(load_backend("tiny", args.weights, "cpu").model.cfg.tto, list(args.toggles),
                     not args.no_from_paper)
    t0 = time.perf_counter()
    cases = make_cases(seeds, kinds)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    log(f"{len(cases)} scenes rendered in {time.perf_counter() - t0:.0f} s; {len(rows)} rows")
    result = measure(rows, cases, weights=args.weights, steps=args.steps, log=log)
    command = "python scripts/paper_toggles.py " + " ".join(sys.argv[1:] if argv is None else argv)
    result.update(command=command, date=date.today().isoformat(), seconds=time.perf_counter() - t0,
                  cpu=platform.processor() or platform.machine(), threads=args.threads,
                  torch=torch.__version__, training_seed_collisions=clash)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "toggles.json").write_text(json.dumps(_jsonable(result), indent=2, allow_nan=False) + "\n")
    (out / "toggles.md").write_text(markdown(result, command))
    print(markdown(result, command))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
