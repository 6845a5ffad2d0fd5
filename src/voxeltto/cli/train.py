"""``voxeltto train CONFIG [key=value ...]``: train the head (or, in mode vfm, a small VFM).

CONFIG is a YAML/JSON file (``configs/paper.yaml``) or a preset name (``paper``, ``tiny-head``,
``toy``, ``vfm-tiny``); overrides are dotted ``key=value`` pairs, e.g. ``optim.lr=1e-5
run.out_dir=runs/x``. Under ``torchrun`` every rank runs this same command.
"""

from __future__ import annotations

import argparse
from pathlib import Path

# what Ctrl-C leaves (see voxeltto.cli.main): checkpoints are written atomically as training goes
INTERRUPTED = "checkpoints written before it are kept; the same command resumes from the last one"


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "train", help="train the Gaussian head (VFM frozen) or a small VFM",
        description="Train from a config file or preset, with dotted key=value overrides. "
                    "Multi-GPU: torchrun --nproc_per_node=N -m voxeltto.train CONFIG ... "
                    "(see docs/training.md)",
    )
    p.add_argument("config", help="YAML/JSON config file, or a preset name (paper, tiny-head, toy, vfm-tiny)")
    p.add_argument("overrides", nargs="*",
                   help="dotted overrides, e.g. optim.lr=1e-5 run.out_dir=runs/x (options go before CONFIG)")
    p.add_argument("--check", action="store_true",
                   help="validate config, data paths and checkpoint compatibility, then exit")
    return p


def load_config(spec: str, overrides: list[str]):
    from voxeltto.train.config import ConfigError, TrainConfig

    path = Path(spec)
    if path.suffix in (".yaml", ".yml", ".json") or path.exists():
        cfg = TrainConfig.load(path)
    elif spec in TrainConfig.presets():
        cfg = TrainConfig.preset(spec)
    else:
        raise ConfigError(f"{spec!r} is neither a config file nor a preset; presets: {TrainConfig.presets()}")
    return cfg.override(overrides) if overrides else cfg


def run(args: argparse.Namespace) -> int:
    from voxeltto.core.distributed import init_distributed, shutdown_distributed
    from voxeltto.train.loop import preflight, train

    cfg = load_config(args.config, list(args.overrides))
    if args.check:
        info = init_distributed(cfg.run.device)
        try:
            prep = preflight(cfg, info)
        finally:
            shutdown_distributed(info)
        where = (f"resumes from step {prep.resume.step}" if prep.resume is not None
                 else "an earlier run folder of voxeltto train" if prep.own_run else "new")
        print(f"config OK: mode {cfg.mode}, model {cfg.model.kind}/{cfg.model.preset}, "
              f"{cfg.optim.steps} steps, out_dir {cfg.run.out_dir} ({where})")
        return 0
    res = train(cfg)
    if not res.losses:
        print(f"nothing to do: {res.out_dir} is already at step {res.start_step} of {cfg.optim.steps}")
    else:
        print(f"trained steps {res.start_step}..{res.start_step + len(res.losses)}: "
              f"loss {res.losses[0]:.4f} -> {res.losses[-1]:.4f}; checkpoint {res.last_checkpoint}")
    return 0
