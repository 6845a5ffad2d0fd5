"""The notes printed under the evaluation's tables: how depth was scaled and aligned, and where the
DTU surface metric came from (or why it is n/a)."""

from __future__ import annotations

from .protocols import (
    Setting,
)
from .surface import SurfaceConfig

__all__ = ["DEFAULT_ALIGN_NOTE", "PAPER_ALIGN_NOTE", "TNT_DEPTH_NOTE", "depth_note", "surface_note"]

PAPER_ALIGN_NOTE = (
    "the alignments the paper states: w/o TTO, the Umeyama Sim(3) of the predicted to the given "
    "context camera centres (§ Preliminaries and Challenges: the VFM's cameras 'even after Umeyama "
    "SIM(3) alignment'; centres only, with the project's fallback to the camera axes for collinear or "
    "planar centres, and the first camera below 3 views), its scale also the w/o TTO depth's; TTO "
    "rows, the first-camera alignment of the TTO loss (§ Test-Time Optimization for VFMs: 'We fix "
    "the first ground-truth camera pose to the identity matrix', translations over their mean norm)"
)
DEFAULT_ALIGN_NOTE = (
    "no-tto: pose-aware Umeyama Sim(3) of the predicted to the given context cameras, fitted on the "
    "camera centres and three points along each camera's axes (umeyama_axes; first camera below 3 "
    "views); TTO rows: first camera + unit mean distance (the TTO frame). --protocol paper fits the "
    "no-TTO rows on the centres alone, as the paper states"
)
TNT_DEPTH_NOTE = (
    "Tanks and Temples has no depth maps, so its depth rows are n/a. Its ground truth is a laser "
    "scan (FARO) point cloud per scene with the transform into the COLMAP frame "
    "(<scene>.ply, <scene>_trans.txt, <scene>_COLMAP_SfM.log); the paper could have had depth by "
    "rendering that scan, aligned into the cameras' frame, into each test camera (z-buffered "
    "points, holes left invalid). The reader here reads the 3DGS tandt_db layout (images + COLMAP "
    "model), which holds no scan, so no depth is computed: RGB metrics only."
)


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
