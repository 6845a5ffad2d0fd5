"""Refinement as a step of a reconstruction: ``reconstruct --refine N`` and ``voxeltto refine``.

The feed-forward scene is made from the views at the model's processed size; refinement fits it to
the views at the size they were given (the detail the model never saw is what it can add). The
output cameras, at the processed size, are carried to the input size by undoing the centre crop
and the scaling that :func:`voxeltto.pipeline.sizing.fit_size` recorded in ``summary["sizing"]``
(:func:`~.sizing.input_size_cameras`), and carried back for the outputs
(:func:`~.sizing.processed_size_cameras`).
After the optimisation the input views are rendered again at the processed size, so that the
summary's input-view metrics keep their meaning (``metrics_at``), and the held-out views, when
there are some, are scored at their own size.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from voxeltto.core.errors import InputError
from voxeltto.data.views import Views
from voxeltto.refine import RefineConfig, refine

from .backend import say
from .outputs import check_scene_dir, load_scene, unique_stems
from .scene import Reconstruction, evaluate_views, input_metrics, render_views
from .sizing import apply_sizing, input_size_cameras, processed_size_cameras

__all__ = ["load_reconstruction", "read_summary", "refine_reconstruction"]


def refine_reconstruction(rec: Reconstruction, full: Views, config: RefineConfig, *,
                          test: Views | None = None,
                          keep_partial: bool = False, progress: bool = True, device: str = "cpu",
                          renderer: str = "V", median_bisect: int = 0) -> Reconstruction:
    """``rec`` with its scene (and, unposed, its cameras) refined against ``full``: the same views
    as ``rec.views`` at their input size (module doc). ``test``: held-out views (user frame,
    posed runs only) for the curve and the summary's test-view metrics. Returns a new
    :class:`Reconstruction`; the summary gains a ``refine`` block (the curve, the config, the
    density-control log) and ``metrics["test views"]`` where ``test`` is given."""
    if list(full.names) != list(rec.views.names):
        raise InputError("refine: the images do not match the scene's views (names differ)")
    sizing = rec.summary["sizing"]
    cams_in = input_size_cameras(rec.cameras, sizing)
    if (full.height, full.width) != (cams_in.height, cams_in.width):
        raise InputError(f"refine: the images are {full.height}x{full.width} but the scene was reconstructed "
                         f"from {cams_in.height}x{cams_in.width} images")
    if test is not None and not rec.posed:
        raise InputError("held-out views need the given cameras (a posed run): an unposed scene is in the "
                         "model's frame, where a held-out view has no camera")
    g = rec.gaussians.to(device)
    masks = None if full.masks is None else full.masks.to(device)
    say(progress, f"refining {len(g)} Gaussians on {len(full)} views at {full.height}x{full.width} "
                  f"({config.steps} steps, {config.render_mode}) ...")
    t0 = time.perf_counter()
    res = refine(g, full.images.to(device), cams_in.to(device), config, posed=rec.posed, masks=masks,
                 test_images=None if test is None else test.images, test_cameras=None if test is None else
                 test.cameras.to(device), keep_partial=keep_partial, progress=progress)
    cams = processed_size_cameras(res.cameras.to("cpu"), sizing)
    gauss = res.gaussians
    say(progress, f"rendering {len(cams)} input views ({len(gauss)} Gaussians, {renderer}) ...")
    renders, rdepth, ralpha = render_views(gauss.to(device), cams.to(device), renderer, progress=progress,
                                           median_bisect=median_bisect)
    summary = dict(rec.summary)
    summary["refine"] = res.summary()
    before = summary["metrics"]["input views"]
    summary["metrics"] = {**summary["metrics"], "input views before refine": before,
                          "input views": input_metrics(renders, rec.views.images.float().cpu(),
                                                        None if rec.views.masks is None else rec.views.masks)}
    summary["counts"] = {**summary["counts"], "gaussians": len(gauss)}
    out = dataclasses.replace(rec, gaussians=gauss, cameras=cams, renders=renders, render_depth=rdepth,
                              render_alpha=ralpha, summary=summary, gaussian_conf=None)
    if test is not None:
        m, _, _ = evaluate_views(out, test, renderer=renderer, median_bisect=median_bisect)
        summary["metrics"]["test views"] = m
        summary["metrics_at"] = {**summary.get("metrics_at", {}), "test views": [test.height, test.width]}
    summary["timings_s"] = {**summary.get("timings_s", {}), "refine": round(time.perf_counter() - t0, 4)}
    return out


def read_summary(scene_dir: str | Path) -> dict:
    """The ``summary.json`` of a ``reconstruct`` output folder (:class:`InputError`, one line, when
    it cannot be read or is not such a summary)."""
    path = Path(scene_dir) / "summary.json"
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read the summary of a `voxeltto reconstruct` output "
                         f"({e})") from None
    if not isinstance(summary, dict) or not isinstance(summary.get("sizing"), dict) or "posed" not in summary:
        raise InputError(f"{path}: not the summary of a `voxeltto reconstruct` output")
    return summary


def load_reconstruction(scene_dir: str | Path, full: Views, summary: dict | None = None) -> Reconstruction:
    """The :class:`Reconstruction` of a ``reconstruct`` output folder, with ``full`` (its input
    views at their given size, in the scene's view order, cameras or not) behind it: the scene,
    its cameras, the per-view depth and confidence maps, the summary; the renders are left empty
    (:func:`refine_reconstruction` renders them)."""
    d = check_scene_dir(scene_dir)
    summary = read_summary(d) if summary is None else summary
    sizing, posed = summary["sizing"], bool(summary["posed"])
    g, cams, names = load_scene(d)
    if cams is None:
        raise InputError(f"{d}: no cameras.json; refinement needs the scene's cameras")
    if list(names) != list(full.names):
        missing = sorted(set(names) - set(full.names))
        raise InputError(f"{d}: the images do not match the scene's views"
                         + (f" (no image for {missing[:3]})" if missing else " (order or names differ)"))
    views = apply_sizing(full, sizing)
    views = Views(views.images, cams, views.depths, list(views.names), dict(views.meta), views.masks)
    maps = {}
    for sub in ("depth", "conf"):
        arrs = []
        for s in unique_stems(list(names)):
            f = d / sub / f"{s}.npy"
            try:
                arrs.append(torch.from_numpy(np.load(f, allow_pickle=False)).float())
            except (OSError, ValueError) as e:
                raise InputError(f"{f}: cannot read the scene's {sub} map ({e})") from None
        maps[sub] = torch.stack(arrs)
    empty = torch.zeros(0)
    return Reconstruction(views, posed, g, cams, maps["depth"], maps["conf"], empty, empty, empty, summary)
