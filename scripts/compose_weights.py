"""Write one whole-model ``tiny`` weights file (keys ``vfm.*`` / ``head.*``) from a VFM and a head.

    python scripts/compose_weights.py VFM HEAD OUT [--note TEXT]
    python scripts/compose_weights.py --extract-vfm WHOLE OUT   # the vfm.* part alone (for model.vfm_weights)

VFM: a VFM-only safetensors (a ``voxeltto train`` VFM checkpoint's weights.safetensors) or a
whole-model file (its ``vfm.*`` keys are taken); HEAD: a head checkpoint's weights.safetensors,
a whole-model file (its ``head.*`` keys), or ``none`` for the seeded initialisation
(``torch.manual_seed(0)``, as :func:`voxeltto.pipeline.load_backend` builds it). Both are loaded
strictly into the preset's model; OUT is written atomically with provenance metadata.
"""

from __future__ import annotations

import argparse
import sys

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file


def _part(path: str, prefix: str) -> dict:
    sd = load_file(path)
    if any(k.startswith(prefix + ".") for k in sd):
        return {k[len(prefix) + 1:]: v for k, v in sd.items() if k.startswith(prefix + ".")}
    return sd


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("vfm")
    p.add_argument("head", nargs="?")
    p.add_argument("out", nargs="?")
    p.add_argument("--note", default="", help="free text stored in the file's metadata")
    p.add_argument("--extract-vfm", action="store_true",
                   help="write VFM's vfm.* tensors (prefix dropped) to HEAD")
    args = p.parse_args(argv)
    from voxeltto.io.atomic import atomic_path
    from voxeltto.model import VoxelTTO

    if args.extract_vfm:  # usage: --extract-vfm WHOLE OUT (OUT in the second position)
        if not args.head or args.out:
            p.error("--extract-vfm takes WHOLE OUT")
        torch.manual_seed(0)
        vfm = VoxelTTO.from_preset("tiny").vfm
        vfm.load_state_dict(_part(args.vfm, "vfm"))  # strict: every key of the preset's VFM
        with atomic_path(args.head) as tmp:
            save_file({k: v.detach().contiguous() for k, v in vfm.state_dict().items()}, str(tmp),
                      metadata={"preset": "tiny", "part": "vfm", "from": args.vfm})
        print(f"wrote {args.head}: the VFM of {args.vfm}")
        return 0
    if not args.head or not args.out:
        p.error("need VFM HEAD OUT")

    torch.manual_seed(0)  # the same initialisation as load_backend's
    model = VoxelTTO.from_preset("tiny")
    model.vfm.load_state_dict(_part(args.vfm, "vfm"))
    if args.head != "none":
        model.head.load_state_dict(_part(args.head, "head"))
    meta = {"preset": "tiny", "licence": "Apache-2.0", "head_trained": str(args.head != "none"),
            "recipe": "scripts/train_demo_weights.sh"}
    if args.note:
        meta["note"] = args.note
    with safe_open(args.vfm, "pt") as f:
        if (f.metadata() or {}).get("recipe"):
            meta["vfm_from"] = args.vfm
    sd = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    with atomic_path(args.out) as tmp:
        save_file(sd, str(tmp), metadata=meta)
    print(f"wrote {args.out}: {len(sd)} tensors")
    return 0


if __name__ == "__main__":
    sys.exit(main())
