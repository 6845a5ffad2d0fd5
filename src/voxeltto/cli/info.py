"""``voxeltto info``: parameter counts per module of a preset, built on the meta device (no
weights are allocated, so even da3-giant is instant)."""

from __future__ import annotations

import argparse
import json

import torch
from torch import nn

EXAMPLES = """examples:
  voxeltto info --preset da3-small
  voxeltto info --preset da3-giant --json > giant.json
"""

# Which VoxelTTO sub-modules form which reported group (matched on attribute names).
_HEAD_GROUPS = (("dpt", "feature DPT"), ("unet", "U-Net"), ("u_net", "U-Net"), ("dec", "decoder"))


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("info", help="parameter counts per module of a preset (meta device)",
                       description="Print trainable and total parameter counts per module (VFM, feature "
                                   "DPT, U-Net, decoder, LoRA adapters) of a preset without allocating "
                                   "its weights.",
                       epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", required=True, help="preset name (see the error message for the list)")
    p.add_argument("--lora-rank", type=int, default=8, help="LoRA rank counted for the adapters (default 8)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    return p


def _count(mods: list[nn.Module]) -> int:
    seen, n = set(), 0
    for m in mods:
        for p in m.parameters():
            if id(p) not in seen:
                seen.add(id(p))
                n += p.numel()
    return n


def parameter_table(preset: str, lora_rank: int = 8) -> dict[str, dict[str, int]]:
    """{module: {"trainable": n, "total": n}} plus a "total" row, for ``preset``.

    Trainable follows the project's recipe: the VFM is frozen, the head (feature DPT, U-Net,
    decoder) trains, the LoRA adapters train only during TTO (counted as trainable).
    """
    from voxeltto.build import available_presets, build_model, check_preset

    check_preset(preset)
    presets = available_presets()
    rows: dict[str, dict[str, int]] = {}
    with torch.device("meta"):
        if presets[preset] == "model":
            model, _ = build_model(preset, "random", seed=None, device="meta")
            vfm, head = model.vfm, model.head
            groups: dict[str, list[nn.Module]] = {}
            for name, child in head.named_children():
                if child is vfm:
                    continue
                label = next((g for key, g in _HEAD_GROUPS if key in name.lower()), name)
                groups.setdefault(label, []).append(child)
            if vfm is not None:
                rows["VFM"] = {"trainable": 0, "total": _count([vfm])}
            for label, mods in groups.items():
                rows[label] = {"trainable": _count(mods), "total": _count(mods)}
            cfg = vfm.cfg if vfm is not None else None
        else:
            from voxeltto.vfm import DA3Config, DA3Net

            cfg = DA3Config.preset(preset)
            rows["VFM"] = {"trainable": 0, "total": _count([DA3Net(cfg)])}
    if cfg is not None:
        try:
            from voxeltto.vfm.lora import count_lora_params_for

            n = int(count_lora_params_for(cfg, rank=lora_rank))
            rows[f"LoRA adapters (rank {lora_rank})"] = {"trainable": n, "total": n}
        except ImportError:
            pass
    rows["total"] = {"trainable": sum(r["trainable"] for r in rows.values()),
                     "total": sum(r["total"] for r in rows.values())}
    return rows


def _human(n: int) -> str:
    for div, unit in ((1e9, "B"), (1e6, "M"), (1e3, "K")):
        if n >= div:
            return f"{n / div:.2f} {unit}"
    return str(n)


def _process_res(preset: str) -> int | None:
    """The longest image side a model preset runs at (None for a bare VFM preset)."""
    from voxeltto.model import VoxelTTOConfig

    return VoxelTTOConfig.preset(preset).process_res if preset in VoxelTTOConfig.presets() else None


def run(args: argparse.Namespace) -> int:
    from voxeltto.core.errors import InputError

    if args.lora_rank < 1:
        raise InputError(f"--lora-rank must be a positive rank, got {args.lora_rank}")
    rows = parameter_table(args.preset, args.lora_rank)
    size = _process_res(args.preset)
    if args.json:
        print(json.dumps({"preset": args.preset, "modules": rows, "process_res": size}, indent=2))
        return 0
    w = max(len(k) for k in rows)
    print(f"preset {args.preset} (counted on the meta device)")
    if size is not None:
        print(f"runs at a longest image side of {size} px (larger images are scaled down, aspect kept)")
    print(f"{'module':<{w}}  {'trainable':>14}  {'total':>14}")
    for k, r in rows.items():
        print(f"{k:<{w}}  {r['trainable']:>14,}  {r['total']:>14,}   ({_human(r['total'])})")
    print("trainable: the head trains (voxeltto train), the VFM stays frozen, the LoRA adapters train "
          "only during TTO")
    return 0
