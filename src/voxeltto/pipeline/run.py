"""The reconstruction API behind ``voxeltto reconstruct`` and ``voxeltto demo``.

    views = load_input("photos/", "transforms.json")          # voxeltto.data
    rec = reconstruct(views, ReconstructOptions(preset="tiny"))
    write_reconstruction(rec, "out/")                          # voxeltto.pipeline.outputs

:func:`reconstruct` is wiring, one step after the other: the inputs checked and chosen
(:func:`prepare_views`), the model loaded (a :class:`Backend`, :mod:`voxeltto.pipeline.backend`),
the images fitted to its size (:func:`fit_views`), a route run (:mod:`voxeltto.pipeline.routes`:
unposed, posed with TTO, camera encoder, windows), the input views rendered and scored
(:mod:`voxeltto.pipeline.scene`), the summary made (:mod:`voxeltto.pipeline.summary`), then the
refinement (:mod:`voxeltto.pipeline.refinement`) or the held-out views scored. Writing the scene
folder is :mod:`voxeltto.pipeline.outputs`; building the model and finding its weights
:mod:`voxeltto.build`.

Frames: without cameras everything is in the model's frame (first camera = identity, DA3's
scale). With cameras the backend returns Gaussians and cameras in the user's frame and units
(TTO undoes its normalisation), so test views given by the user render in place.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from typing import Any

import numpy as np
import torch

from voxeltto.build import DEFAULT_PRESET, TINY_NOTE
from voxeltto.core import Cameras
from voxeltto.core.distributed import DistInfo
from voxeltto.core.errors import InputError
from voxeltto.core.timing import StageTimer
from voxeltto.data.views import Views

from .backend import Backend, load_backend, say
from .options import ReconstructOptions
from .refinement import refine_reconstruction
from .routes import ROUTE_RUNS, RouteInput, RouteResult, choose_route
from .scene import Reconstruction, evaluate_views, input_metrics, render_views
from .sizing import fit_views
from .summary import run_summary

__all__ = [
    "check_intrinsics", "prepare_views", "reconstruct", "select_views", "split_holdout",
]


def split_holdout(views: Views, k: int) -> tuple[Views, Views]:
    """(inputs, held-out): ``k`` views evenly spaced inside the sequence are held out; the first
    view (it holds the frame) always stays an input."""
    n = len(views)
    if k < 1 or n - k < 2:
        raise InputError(f"--holdout {k} of {n} views leaves {n - k} input views; at least 2 must stay "
                         "inputs")
    test = sorted({min(n - 1, max(1, round(n / (k + 1) * (j + 1)))) for j in range(k)})
    if len(test) < k:
        raise InputError(f"--holdout {k}: cannot spread {k} held-out views over {n} views")
    inputs = views.select([i for i in range(n) if i not in test])
    inputs.meta = {**views.meta, "holdout": [views.names[i] for i in test]}
    return inputs, views.select(test)


def select_views(views: Views, max_views: int | None) -> Views:
    """At most ``max_views`` views, evenly spaced in input order (first and last kept)."""
    if max_views is None or len(views) <= max_views:
        return views
    if max_views == 1:
        return views.select([0])
    idx = np.unique(np.round(np.linspace(0, len(views) - 1, max_views)).astype(int))
    return views.select(idx.tolist())


def check_intrinsics(cams: Cameras, names: list[str]) -> None:
    """Refuse intrinsics no real camera has, before any work: focal lengths outside 0.05..50 x
    the longest image side (fields of view of ~1 to ~170 degrees) or a principal point more than
    one image size outside the image. Raises :class:`InputError` naming the view and the values."""
    h, w = cams.height, cams.width
    size = max(h, w)
    K = cams.K.double()
    for i in range(len(cams)):
        fx, fy, cx, cy = (float(K[i, 0, 0]), float(K[i, 1, 1]), float(K[i, 0, 2]), float(K[i, 1, 2]))
        where = f"camera of {names[i] if i < len(names) else f'view {i}'} ({h}x{w} image)"
        for n, f in (("fx", fx), ("fy", fy)):
            if not 0.05 * size <= f <= 50 * size:
                raise InputError(f"{where}: focal length {n} = {f:g} px is implausible (expected "
                                 f"{0.05 * size:g}..{50 * size:g} px, fields of view of ~1..170 deg); the "
                                 "cameras file's intrinsics must be in pixels of these images")
        if not (-w <= cx <= 2 * w and -h <= cy <= 2 * h):
            raise InputError(f"{where}: principal point ({cx:g}, {cy:g}) px lies far outside the image; the "
                             "cameras file's intrinsics must be in pixels of these images")


def _check_views(views: Views) -> None:
    if len(views) == 0:
        raise InputError("no input views")
    if not torch.isfinite(views.images).all():
        raise InputError("input images contain NaN or infinite values")
    if views.meta.get("has_cameras", True):
        c = views.cameras
        bad = [views.names[i] for i in range(len(views))
               if not (torch.isfinite(c.w2c[i]).all() and torch.isfinite(c.K[i]).all())]
        if bad:
            raise InputError(f"cameras of view(s) {bad[:5]} contain NaN or infinite values; "
                             "fix the cameras file")
        check_intrinsics(c, views.names)


def prepare_views(views: Views, opt: ReconstructOptions) -> tuple[Views, Views | None, bool]:
    """(input views, held-out views or None, posed): the views checked (:class:`InputError` for
    empty or non-finite inputs, implausible intrinsics, too few posed views), ``max_views`` of
    them chosen and ``holdout`` of them held out."""
    _check_views(views)
    views = select_views(views, opt.max_views)
    posed = bool(views.meta.get("has_cameras", False))
    test: Views | None = None
    if opt.holdout:
        if not posed:
            raise InputError("--holdout needs --cameras: a held-out view is placed by its given camera, "
                             "and an unposed run's frame is the model's own")
        views, test = split_holdout(views, opt.holdout)
    if posed and len(views) < 2:
        raise InputError(f"only {len(views)} view with a camera: the given cameras need at least 2 views "
                         "(test-time optimization aligns the model to them); pass more images, or drop "
                         "--cameras for an unposed run in the model's frame")
    return views, test, posed


def _load(opt: ReconstructOptions, timer: StageTimer) -> Backend:
    say(opt.progress, f"loading model (preset {opt.preset or 'default'}) ...")
    with timer("load_model"):
        backend = load_backend(opt.preset, opt.weights, opt.device, route=opt.route)
    if opt.weights is None and (opt.preset or DEFAULT_PRESET) == "tiny":
        print(TINY_NOTE, file=sys.stderr)
    return backend


def reconstruct(views: Views, options: ReconstructOptions | None = None, *,
                backend: Backend | None = None, dist: DistInfo | None = None) -> Reconstruction | None:
    """Run the pipeline on ``views`` (module docstring); cameras are used when
    ``views.meta["has_cameras"]`` is true (as :func:`voxeltto.data.load_input` sets it).

    dist: the ``torchrun`` process group (:func:`voxeltto.core.distributed.init_distributed`), every
    rank calling with the same views and options: a windowed run spreads its windows over the ranks
    (:func:`voxeltto.pipeline.windows.predict_windows`) and rank 0 decodes, renders and returns
    the reconstruction; the other ranks return None. A run of one window runs on rank 0 alone."""
    opt = (options or ReconstructOptions()).validate()
    if dist is not None and dist.enabled and not dist.is_main:
        opt = dataclasses.replace(opt, progress=False)
    timer, t_all = StageTimer(), time.perf_counter()
    views, test, posed = prepare_views(views, opt)
    backend = backend if backend is not None else _load(opt, timer)
    full = views  # at the size given: what the refinement fits
    views, sizing = fit_views(views, backend)
    if sizing["resized"] or sizing["cropped"]:
        say(opt.progress, sizing["note"])
    # the user's masks (reconstruct --masks / --mask-color): masked-out pixels are not lifted, do
    # not vote in the depth-scale fits and are left out of the input-view metrics
    masks = None if views.masks is None else views.masks.to(opt.device)
    inp = RouteInput(backend, views, views.images.to(opt.device), masks, posed, opt, timer, dist)
    route = choose_route(inp)
    if dist is not None and dist.enabled and route != "windows" and not dist.is_main:
        return None  # one pass: rank 0 runs it
    result = ROUTE_RUNS[route](inp)
    if result is None:  # another rank decodes and writes
        return None
    rec = _scene(inp, result, sizing, test, t_all)
    rec = _after(rec, full, test, opt)
    rec.summary["timings_s"]["total"] = round(time.perf_counter() - t_all, 4)
    return rec


def _scene(inp: RouteInput, result: RouteResult, sizing: dict[str, Any], test: Views | None,
           t_all: float) -> Reconstruction:
    """The route's prediction as a :class:`Reconstruction`: input views rendered and scored,
    the summary made."""
    opt, pred, views = inp.opt, result.pred, inp.views
    g = pred.gaussians.detach().to("cpu", torch.float32)
    cams = pred.cameras.to("cpu", torch.float32)
    say(opt.progress, f"rendering {len(cams)} input views ({len(g)} Gaussians, {opt.renderer}) ...")
    with inp.timer("render"):
        # on the run's device (the renderer's CUDA paths); the maps come back on the CPU
        renders, rdepth, ralpha = render_views(g.to(opt.device), cams.to(opt.device), opt.renderer,
                                               progress=opt.progress,
                                               median_bisect=opt.median_steps(inp.posed))
    masks = None if inp.masks is None else inp.masks.cpu()
    metrics = input_metrics(renders, views.images.float().cpu(), masks)
    timings = {**inp.timer.rounded(), "total": round(time.perf_counter() - t_all, 4)}
    options = {k: v for k, v in dataclasses.asdict(opt).items() if k != "progress"}
    options["median_bisect"] = opt.median_steps(inp.posed)  # the value the depth renders used
    summary = run_summary(options, inp.backend.name, views, inp.posed, opt.route, sizing, result, len(g),
                          metrics, timings, test).to_dict()
    kv = None if pred.gaussian_conf is None else pred.gaussian_conf.detach().float().cpu()
    return Reconstruction(views, inp.posed, g, cams, pred.depth.detach().float().cpu(),
                          pred.conf.detach().float().cpu(), renders, rdepth, ralpha, summary, kv)


def _after(rec: Reconstruction, full: Views, test: Views | None, opt: ReconstructOptions) -> Reconstruction:
    """The steps after the feed-forward scene: the refinement (it scores the held-out views
    itself), else the held-out views scored."""
    if opt.refine:
        return refine_reconstruction(rec, full.to("cpu"), opt.refine_settings(), test=test,
                                     keep_partial=opt.keep_partial, progress=opt.progress, device=opt.device,
                                     renderer=opt.renderer, median_bisect=opt.median_steps(rec.posed))
    if test is not None:
        m, _, _ = evaluate_views(rec, test, renderer=opt.renderer, progress=opt.progress,
                                 median_bisect=opt.median_steps(rec.posed))
        rec.summary["metrics"]["test views"] = m
        rec.summary["metrics_at"]["test views"] = [test.height, test.width]
    return rec
