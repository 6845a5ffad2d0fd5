"""The runtime breakdown of an evaluation: seconds per module group of the model (a
:class:`voxeltto.core.timing.StageTimer` with module groups) and per stage, as ``runtime.json`` and
its chart."""

from __future__ import annotations

from torch import nn

from voxeltto.core.timing import StageTimer

__all__ = ["model_timer", "runtime_breakdown"]


def model_timer(model) -> StageTimer:
    """A :class:`StageTimer` over the module groups of a :class:`voxeltto.model.VoxelTTO` (absent
    parts are skipped)."""
    g: dict[str, list[nn.Module]] = {}
    vfm = getattr(model, "vfm", None)
    if vfm is not None:
        blocks = getattr(getattr(getattr(vfm, "backbone", None), "pretrained", None), "blocks", None)
        if blocks is not None:
            g["VFM ViT blocks"] = list(blocks)
        g["VFM depth head"] = [m for m in [getattr(vfm, "head", None)] if m is not None]
        g["VFM camera enc/dec"] = [
            m for m in [getattr(vfm, "cam_enc", None), getattr(vfm, "cam_dec", None)] if m is not None
        ]
    head = getattr(model, "head", None)
    if head is not None:
        for name, attr in (
            ("feature DPT", "feature_dpt"),
            ("sparse U-Net", "unet"),
            ("decoder", "decoder"),
        ):
            if getattr(head, attr, None) is not None:
                g[name] = [getattr(head, attr)]
        g["_head"] = [head]
    dev = next(iter(model.parameters())).device if any(True for _ in model.parameters()) else None
    return StageTimer(sync=dev is not None and dev.type == "cuda", groups={k: v for k, v in g.items() if v})

def runtime_breakdown(
    modules: dict[str, float], reconstruct_s: float, render_s: float, uses_tto: bool
) -> dict[str, float]:
    """Chart entries from the module timer, the reconstruction and the render times: the head's
    own time minus its sub-modules is "lift + voxelize"; what the modules do not cover of the
    reconstruction is "TTO (LoRA steps, alignment)" with TTO, "other" without."""
    m = dict(modules)
    head = m.pop("_head", None)
    out = {k: v for k, v in m.items()}
    if head is not None:
        out["lift + voxelize"] = max(
            head - sum(m.get(k, 0.0) for k in ("feature DPT", "sparse U-Net", "decoder")), 0.0
        )
    covered = sum(m.values()) + (
        head - sum(m.get(k, 0.0) for k in ("feature DPT", "sparse U-Net", "decoder"))
        if head is not None
        else 0.0
    )
    out["TTO (LoRA steps, alignment)" if uses_tto else "other"] = max(reconstruct_s - covered, 0.0)
    out["render"] = render_s
    return out
