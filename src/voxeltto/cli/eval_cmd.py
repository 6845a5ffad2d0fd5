"""``voxeltto eval``: the input-view / test-view RGB-D protocols on a dataset, with and without TTO."""

from __future__ import annotations

import argparse
import sys

from voxeltto.core.errors import InputError
from voxeltto.render import RENDER_MODES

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


def add_parser(sub) -> argparse.ArgumentParser:
    from voxeltto.data.datasets import DATASETS
    from voxeltto.eval.protocols import PAPER_PROCESS_RES, PROTOCOLS

    p = sub.add_parser(
        "eval",
        help="evaluate on a dataset (RGB-D input/test-view protocols)",
        description="Evaluate VoxelTTO on a dataset: input-view and test-view RGB-D "
        "novel-view synthesis, with and without TTO; writes JSON, CSV, "
        "Markdown tables and figures.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--dataset", choices=sorted(DATASETS), help="dataset reader (required unless --combine)")
    p.add_argument("--root", metavar="PATH", help="dataset root, as distributed (required unless --combine)")
    p.add_argument("--scenes", nargs="+", metavar="SCENE", help="scenes to evaluate (default: all)")
    p.add_argument(
        "--weights",
        metavar="PATH_OR_HUB_ID",
        help="model weights (as reconstruct --weights; 'random' = untrained, smoke tests only)",
    )
    p.add_argument("--preset", help="model preset (see `voxeltto info --preset ...`)")
    p.add_argument(
        "--override",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="model config override, e.g. head.decoder.gaussians_per_voxel=1 (repeatable)",
    )
    p.add_argument(
        "--tto-steps", type=int, default=20, help="TTO iterations of the 'tto' setting (default 20)"
    )
    p.add_argument(
        "--settings", default="no-tto,tto",
        help="comma-separated: no-tto, camera-enc (the VFM conditioned on the context cameras, no TTO), "
             "tto, tto@N, refine@N (TTO, then N steps of voxeltto.refine against the context views; "
             "default no-tto,tto; --protocol paper on DTU adds camera-enc)"
    )
    p.add_argument("--renderer", choices=RENDER_MODES, default="V", help="renderer at evaluation (default V)")
    p.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        default="default",
        help="default (ours) or paper: the paper's TTO route (PAPER_CHOICES), one first-camera pose "
        "alignment for every row, 'w/o TTO' = the frozen VFM's prediction, the depth-loss ablation "
        f"without both depth terms, {PAPER_PROCESS_RES} px (docs/evaluation.md)",
    )
    p.add_argument(
        "--process-res",
        type=int,
        metavar="PX",
        help=f"longest image side the model runs at (default: the preset's; {PAPER_PROCESS_RES} under "
        "--protocol paper); the runtime chart is measured at it",
    )
    p.add_argument(
        "--depth-scale",
        choices=("umeyama", "median"),
        default="umeyama",
        help="no-TTO depth scale policy (after TTO depth is compared unscaled)",
    )
    p.add_argument(
        "--context-views", type=int, metavar="N", help="context views per scene (default: dataset's)"
    )
    p.add_argument("--test-views", type=int, metavar="N", help="test views per scene (default: dataset's)")
    p.add_argument(
        "--window", type=int, metavar="FRAMES", help="frame window of the context (video datasets)"
    )
    p.add_argument("--seed", type=int, default=0, help="frame-selection seed (default 0)")
    p.add_argument("--max-depth", type=float, help="ignore ground-truth depth beyond this")
    p.add_argument(
        "--lpips-weights",
        metavar="FILE",
        help="LPIPS-VGG weights (one file: VGG16 trunk + v0.1 heads); default: the usual lookup",
    )
    p.add_argument("--no-lpips", action="store_true", help="do not compute LPIPS")
    p.add_argument(
        "--dtu-eval-root",
        metavar="PATH",
        help="DTU only: the official evaluation data ('MVS Data' with ObsMask/ and Points/stl/) for "
        "the Chamfer surface metric; default: looked up in --root and its parent",
    )
    p.add_argument(
        "--sweep",
        type=_ints,
        metavar="K1,K2,...",
        help="also sweep TTO iterations (test-view LPIPS and AbsRel vs iterations)",
    )
    p.add_argument("--no-figures", action="store_true", help="write no PNG figures (no matplotlib needed)")
    p.add_argument("--method", default="VoxelTTO", help="row label in the tables")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda[:N]")
    p.add_argument("--quiet", action="store_true", help="no progress output")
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
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    return p


def run(args: argparse.Namespace) -> int:
    from voxeltto.build import check_preset, check_weights
    from voxeltto.core.errors import InputError
    from voxeltto.eval.figures import PlotDependencyMissing
    from voxeltto.eval.options import EvalOptions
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
    if not args.dataset or not args.root:
        raise InputError("--dataset and --root are required (unless --combine)")
    opts = EvalOptions(
        dataset=args.dataset,
        root=args.root,
        scenes=args.scenes,
        preset=args.preset,
        weights=args.weights,
        model_overrides=list(args.override),
        settings=args.settings,
        tto_steps=args.tto_steps,
        renderer=args.renderer,
        depth_scale=args.depth_scale,
        n_context=args.context_views,
        n_test=args.test_views,
        window=args.window,
        seed=args.seed,
        max_depth=args.max_depth,
        device=args.device,
        lpips=not args.no_lpips,
        lpips_weights=args.lpips_weights,
        sweep=args.sweep,
        figures=not args.no_figures,
        method=args.method,
        progress=not args.quiet,
        dtu_eval_root=args.dtu_eval_root,
        protocol=args.protocol,
        process_res=args.process_res,
    )
    check_preset(opts.preset)
    check_weights(opts.weights, opts.preset)
    # before any work: --out is new, empty or an earlier eval folder (every rank checks; rank 0 claims)
    claim_output_dir(args.out, command="eval --ablation" if args.ablation else "eval",
                     inputs=[args.root, args.dtu_eval_root], check_only=True)
    if args.ablation:
        return _run_ablation(args, opts)
    try:
        summary = run_eval(opts, args.out)
    except PlotDependencyMissing as e:
        raise InputError(str(e)) from None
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
        progress=not args.quiet,
    )
    print(
        f"ablation {args.ablation}: {len(res['variants'])} variants, {len(res['trainings'])} trainings -> "
        f"{args.out}/ablation.md",
        file=sys.stdout,
    )
    return 0
