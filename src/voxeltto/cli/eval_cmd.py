"""``voxeltto eval``: the input-view / test-view RGB-D protocols on a dataset, with and without TTO."""

from __future__ import annotations

import argparse
import sys

from voxeltto.core.errors import InputError
from voxeltto.eval.options import EvalOptions

from .flags import Flag, add_option_flags, options_from_args

EXAMPLES = """examples:
  # Replica (NICE-SLAM layout), the bundled tiny model, no-TTO and 20-step TTO
  voxeltto eval --dataset replica --root data/Replica --out out/eval-replica
  # chosen scenes, a checkpoint, 50 TTO steps, the TTO-iteration sweep figure
  voxeltto eval --dataset scannetpp --root data/scannetpp --scenes 0a5c013435 \\
      --weights runs/paper/checkpoints/step_00030000 --preset da3-giant --tto-steps 50 \\
      --sweep 0,5,10,20,50 --out out/eval-scannetpp
  # the paper's protocol: its TTO route, one first-camera alignment, "w/o TTO" rows, 518 px
  voxeltto eval --dataset replica --root data/Replica --protocol paper --out out/eval-replica-paper
  # DTU (IDR layout) with the Chamfer surface metric: official ObsMask/ + Points/stl/ data
  voxeltto eval --dataset dtu --root data/DTU --dtu-eval-root "data/SampleSet/MVS Data" --out out/eval-dtu

  # one table from several runs (label each with --method)
  voxeltto eval --combine out/eval-a out/eval-b --out out/compare
  # an ablation: train one head per variant (trainer config + overrides), evaluate each
  voxeltto eval --dataset replica --root data/Replica --ablation voxel_size --train-config paper \
      --train-override optim.steps=5000 --settings tto --out runs/ablation-voxel

writes into --out: scenes/<scene>.json (split, per-view metrics, poses, timings), per_scene.csv,
aggregate.csv, aggregate.json, tables.md (paper-style tables, depth scale policy stated),
runtime.json + figures/runtime.png, and with --sweep sweep.json/.csv + figures/tto_sweep.png.
LPIPS-VGG is reported when its weights load (see --lpips-weights), else marked unavailable.
Frame selection per dataset: docs/evaluation.md.
"""


def _ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


# how EvalOptions' fields are spelled here (every other field: --its-name, its docstring)
EVAL_FLAGS = {
    "root": Flag(metavar="PATH", note="(required unless --combine)"),
    "scenes": Flag(metavar="SCENE"),
    "weights": Flag(metavar="PATH_OR_HUB_ID"),
    "model_overrides": Flag(name="override", metavar="KEY=VALUE", repeat=True, note="(repeatable)"),
    "n_context": Flag(name="context-views", metavar="N"),
    "n_test": Flag(name="test-views", metavar="N"),
    "window": Flag(metavar="FRAMES"),
    "process_res": Flag(metavar="PX"),
    "lpips_weights": Flag(metavar="FILE"),
    "dtu_eval_root": Flag(metavar="PATH"),
    "sweep": Flag(metavar="K1,K2,...", parse=_ints),
    "lpips": Flag(help="do not compute LPIPS"),
    "figures": Flag(help="write no PNG figures (no matplotlib needed)"),
    "progress": Flag(name="quiet", help="no progress output"),
    "dataset_kwargs": Flag(skip=True),
    "surface": Flag(skip=True),
}


def add_parser(sub) -> argparse.ArgumentParser:
    from voxeltto.data.datasets import DATASETS

    p = sub.add_parser(
        "eval",
        help="evaluate on a dataset (RGB-D input/test-view protocols)",
        description="Evaluate VoxelTTO on a dataset: input-view and test-view RGB-D "
        "novel-view synthesis, with and without TTO; writes JSON, CSV, "
        "Markdown tables and figures.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_option_flags(p, EvalOptions, {
        **EVAL_FLAGS, "dataset": Flag(choices=sorted(DATASETS), note="(required unless --combine)")})
    p.add_argument(
        "--ablation",
        choices=("gaussians_per_voxel", "renderer", "voxel_size", "depth_loss"),
        help="run an ablation study: train every variant, then evaluate it (docs/evaluation.md)",
    )
    p.add_argument(
        "--train-config",
        metavar="PRESET_OR_FILE",
        default="tiny-head",
        help="training config the ablation variants start from (default tiny-head)",
    )
    p.add_argument(
        "--train-override",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="training config override for every ablation variant (repeatable)",
    )
    p.add_argument(
        "--voxel-sizes",
        metavar="S1,S2,...",
        help="voxel sizes of the voxel_size ablation (default the paper's 0.0015,0.002,0.003,0.005)",
    )
    p.add_argument(
        "--combine",
        nargs="+",
        metavar="EVAL_DIR",
        help="instead of evaluating: one table (combined.md/.csv/.json) from earlier --out folders",
    )
    p.add_argument(
        "--paper-tables",
        nargs="+",
        metavar="DIR",
        help="instead of evaluating: the paper's Tables 1-5 (paper_tables.md/.json) from earlier eval and "
             "--ablation folders, the paper's own rows beside ours (voxeltto.eval.paper_tables)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    return p


def run(args: argparse.Namespace) -> int:
    from voxeltto.build import check_preset, check_weights
    from voxeltto.core.errors import InputError
    from voxeltto.eval.runner import run_eval
    from voxeltto.io.outdir import claim_output_dir

    if args.combine:
        from voxeltto.eval.tables import merge_runs
        from voxeltto.io.outdir import staged_output

        with staged_output(args.out, inputs=args.combine, command="eval --combine") as stage:
            rows = merge_runs(args.combine, stage)
        print(
            f"combined {len(args.combine)} runs ({len(rows)} rows) -> {args.out}/combined.md", file=sys.stdout
        )
        return 0
    if args.paper_tables:
        return _paper_tables(args)
    if not args.dataset or not args.root:
        raise InputError("--dataset and --root are required (unless --combine or --paper-tables)")
    opts = options_from_args(EvalOptions, args, EVAL_FLAGS)
    check_preset(opts.preset)
    check_weights(opts.weights, opts.preset)
    # before any work: --out is new, empty or an earlier eval folder (every rank checks; rank 0 claims)
    claim_output_dir(args.out, command="eval --ablation" if args.ablation else "eval",
                     inputs=[args.root, args.dtu_eval_root], check_only=True)
    if args.ablation:
        return _run_ablation(args, opts)
    summary = run_eval(opts, args.out)  # a missing matplotlib is a DependencyError (one line)
    if summary is None:  # a torchrun rank other than 0: rank 0 writes and reports
        return 0
    lp = summary["lpips"]
    print(
        f"evaluated {len(summary['scenes'])} scene(s) of {args.dataset} -> {args.out}/tables.md"
        + ("" if lp["available"] else " (LPIPS unavailable: see tables.md)"),
        file=sys.stdout,
    )
    return 0


def _run_ablation(args: argparse.Namespace, opts) -> int:
    from voxeltto.cli.train import load_config
    from voxeltto.eval.ablations import PAPER_VOXEL_SIZES, ablation_variants, run_ablation

    try:
        sizes = (
            PAPER_VOXEL_SIZES
            if not args.voxel_sizes
            else tuple(float(x) for x in args.voxel_sizes.split(",") if x.strip())
        )
    except ValueError:
        raise InputError(
            f"--voxel-sizes: expected comma-separated numbers, got {args.voxel_sizes!r}"
        ) from None
    base = load_config(args.train_config, list(args.train_override))
    res = run_ablation(
        args.ablation,
        base,
        opts,
        args.out,
        variants=ablation_variants(args.ablation, voxel_sizes=sizes, protocol=opts.protocol),
        progress=args.progress,
    )
    print(
        f"ablation {args.ablation}: {len(res['variants'])} variants, {len(res['trainings'])} trainings -> "
        f"{args.out}/ablation.md",
        file=sys.stdout,
    )
    return 0


def _paper_tables(args: argparse.Namespace) -> int:
    import dataclasses

    from voxeltto.eval.paper_tables import load_runs, paper_tables_markdown
    from voxeltto.eval.tables import write_json
    from voxeltto.io.atomic import atomic_write_text
    from voxeltto.io.outdir import staged_output

    runs, ablations = load_runs(args.paper_tables)  # every folder read and checked before --out is touched
    with staged_output(args.out, inputs=args.paper_tables, command="eval --paper-tables") as stage:
        atomic_write_text(stage / "paper_tables.md", paper_tables_markdown(runs, ablations))
        write_json(stage / "paper_tables.json", {
            "runs": [{k: str(v) if k == "path" else v for k, v in dataclasses.asdict(r).items()}
                     for r in runs],
            "ablations": ablations})
    print(f"the paper's tables from {len(runs)} runs and {len(ablations)} ablations -> "
          f"{args.out}/paper_tables.md", file=sys.stdout)
    return 0
