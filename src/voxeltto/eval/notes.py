"""The notes printed under the evaluation's tables: how depth was scaled and aligned, and where the
DTU surface metric came from (or why it is n/a)."""

from __future__ import annotations

from .protocols import (
    Setting,
)
from .surface import SurfaceConfig

__all__ = ["depth_note", "surface_note"]


def depth_note(settings: list[Setting], depth_scale: str, unit: str, align: str = "umeyama") -> str:
    parts = []
    if any(s.uses_tto for s in settings):
        parts.append("TTO settings: none (TTO puts the scene in the given cameras' units)")
    for s in settings:
        if s.camera_enc:
            parts.append(f"{s.name}: none (the head lifts with the given cameras)")
    for s in settings:
        if s.uses_tto or s.camera_enc:
            continue
        if depth_scale == "median":
            how = "median scaling, median(gt) / median(pred) over all views of the protocol"
        elif align == "first_camera":
            how = ("the first-camera alignment's scale (the given over the predicted mean camera-centre "
                   "distance in the first camera's frame)")
        else:
            how = "Umeyama Sim(3) scale of the predicted to the given context camera centres"
        parts.append(f"{s.name}: {how}")
        break
    return "; ".join(parts) + f". Depth metrics on valid ground-truth pixels; RMSE in {unit}."


def surface_note(status: dict[str, dict], cfg, eval_root, failures: list[str] = ()) -> str:
    """How the DTU Chamfer was computed, and which scenes (or rows) have none and why."""
    cfg = cfg or SurfaceConfig()
    bad = {s: d["reason"] for s, d in status.items() if not d.get("available")}
    if status and len(bad) == len(status) and len(set(bad.values())) == 1:
        return f"unavailable ({next(iter(bad.values()))}); shown as n/a, never as 0."
    text = (
        f"official protocol ({cfg.downsample:g} mm thinning, ObsMask, ground plane, "
        f"{cfg.max_dist:g} mm cap) on the rendered depth of each protocol's views fused into one "
        f"cloud (pixels with alpha >= {cfg.min_alpha:g}"
        + (", object masks applied when the dataset has them" if cfg.use_masks else "")
        + f"), mapped to DTU world mm; evaluation data: {eval_root}."
    )
    if bad or failures:
        text += " n/a for " + "; ".join([f"{s}: {r}" for s, r in bad.items()] + list(failures)) + "."
    return text
