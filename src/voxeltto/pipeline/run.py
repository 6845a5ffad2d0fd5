"""The reconstruction API behind ``voxeltto reconstruct`` and ``voxeltto demo``.

    views = load_input("photos/", "transforms.json")          # voxeltto.data
    rec = reconstruct(views, ReconstructOptions(preset="tiny"))
    write_reconstruction(rec, "out/")                          # voxeltto.pipeline.outputs

Stages: load the model (a :class:`Backend`, :mod:`voxeltto.pipeline.backend`), predict (VFM ->
head -> Gaussians), TTO when cameras were given, render the input views. Writing the scene folder
is :mod:`voxeltto.pipeline.outputs`; building the model and finding its weights :mod:`voxeltto.build`.

Frames: without cameras everything is in the model's frame (first camera = identity, DA3's
scale). With cameras the backend returns Gaussians and cameras in the user's frame and units
(TTO undoes its normalisation), so test views given by the user render in place. Pose errors
are those of :func:`voxeltto.metrics.pose_errors` with ``align="first_camera"`` (each
trajectory in its first camera's frame, unit mean camera-centre distance; errors in the given
cameras' units), averaged over views.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from voxeltto import __version__
from voxeltto.build import DEFAULT_PRESET, TINY_NOTE
from voxeltto.core import Cameras
from voxeltto.core.config import Config
from voxeltto.core.distributed import DistInfo
from voxeltto.core.errors import ConfigError, InputError
from voxeltto.data.views import Views
from voxeltto.metrics import pose_errors
from voxeltto.refine import RefineConfig
from voxeltto.render import RenderMode

from .backend import Backend, Prediction, Route, load_backend, say
from .refinement import refine_reconstruction
from .scene import Reconstruction, evaluate_views, input_metrics, render_views
from .windows import DEFAULT_MAX_VOXELS, DEFAULT_WINDOW, plan_windows, predict_windows

__all__ = [
    "Backend", "Prediction", "Reconstruction", "ReconstructOptions", "StageTimer", "check_device",
    "check_intrinsics",
    "evaluate_views", "fit_size", "fit_views", "reconstruct", "render_views", "select_views", "split_holdout",
]


@dataclass
class ReconstructOptions(Config):
    """How :func:`reconstruct` runs; ``voxeltto reconstruct`` has one flag per field (``--tto-steps``
    for ``tto_steps``; ``tests/test_layers.py`` holds the two to the same defaults and choices).
    Invalid values raise :class:`~voxeltto.core.errors.ConfigError` naming the field."""

    preset: str | None = None
    """Model preset (``voxeltto info``); None: the default preset, ``tiny`` (the bundled demo weights)."""
    weights: str | None = None
    """Weights spec (:mod:`voxeltto.build`: file, folder, ``hf:OWNER/NAME``, ``random``); None: bundled."""
    tto_steps: int = 20
    """TTO iterations when the views have cameras (0: alignment only)."""
    renderer: RenderMode = "V"
    """Renderer of the input-view re-renders: V (stochastic solid) or R (3DGS rasterization)."""
    max_views: int | None = None
    """Use at most this many views, evenly spaced (None: all)."""
    device: str = "cpu"
    """``cpu`` or ``cuda[:N]``."""
    progress: bool = True
    """Progress lines and bars on stderr."""
    depth_refine: bool | None = None
    """Photometric depth refinement after TTO (:mod:`voxeltto.tto.refine`); None: the route's choice."""
    window: int | None = None
    """Views per VFM pass: more views run in windows fused into one voxel grid
    (:mod:`voxeltto.pipeline.windows`); None: windows of 32 when there are more than 32 views; 0:
    never (one pass over all views, memory quadratic in them)."""
    overlap: int = 8
    """Views shared by consecutive windows (their overlap places each window in the first one's frame)."""
    route: Route = "default"
    """Posed route: ``default`` (the preset's TTO settings), ``paper`` (the paper's TTO and lift,
    ``voxeltto.tto.config.PAPER_CHOICES``; docs/paper_fidelity.md) or ``camera_enc`` (no TTO: the VFM
    conditioned on the given cameras through DA3's camera encoder, the paper's "Camera Enc." row;
    one pass, no windows). Unposed runs are the same under every route."""
    holdout: int = 0
    """Hold out this many views (evenly spaced; posed runs): they take no part in the reconstruction
    and are scored at the end (``summary["metrics"]["test views"]``, and the refinement's curve)."""
    refine: int = 0
    """Refinement steps after the feed-forward pass (:mod:`voxeltto.refine`; 0: none): the scene
    optimised against the input views at their given size (:mod:`voxeltto.pipeline.refinement`)."""
    refine_mode: RenderMode = "V"
    """Renderer the refinement optimises through (V or R)."""
    refine_config: str | None = None
    """A YAML file of :class:`~voxeltto.refine.RefineConfig` fields (``refine`` and ``refine_mode``
    set its steps and renderer)."""
    keep_partial: bool = False
    """On Ctrl-C during the refinement, keep (and write) the scene refined so far."""

    def validate(self) -> ReconstructOptions:
        """``self`` when every field is valid, else :class:`ConfigError` naming the field."""
        # the types and choices of every field
        type(self).from_dict({f.name: getattr(self, f.name) for f in dataclasses.fields(self)})
        if self.tto_steps < 0:
            raise ConfigError(f"tto_steps must be >= 0, got {self.tto_steps}", param="tto_steps")
        if self.max_views is not None and self.max_views < 1:
            raise ConfigError(f"max_views must be >= 1, got {self.max_views}", param="max_views")
        check_device(self.device)
        if self.window is not None and self.window != 0:
            plan_windows(self.window + 1, self.window, self.overlap)  # window >= 2, 1 <= overlap < window
        for name in ("holdout", "refine"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}", param=name)
        self.refine_settings()  # the file reads and its fields check now, before any work
        return self

    def refine_settings(self) -> RefineConfig:
        """The refinement's config: ``refine_config``'s file (or the defaults) with ``refine`` steps
        and ``refine_mode``."""
        base = RefineConfig() if self.refine_config is None else RefineConfig.load(self.refine_config)
        return base.replace(steps=self.refine, render_mode=self.refine_mode).validate()


def check_device(device: str) -> None:
    """Refuse a device string torch cannot run here (:class:`ConfigError`)."""
    if device != "cpu" and not device.startswith("cuda"):
        raise ConfigError(f"device must be cpu or cuda[:N], got {device!r}", param="device")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} was asked for but torch sees no CUDA device here; use cpu (or "
                          "install a CUDA build of torch, see README.md)", param="device")


class StageTimer:
    """Wall time per named stage: ``with timer("vfm"): ...``; repeated names accumulate."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - t0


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


def _pose_cams(p: Prediction) -> Cameras:
    return p.pose_cameras if p.pose_cameras is not None else p.cameras


def _mean_errors(pred: Cameras, gt: Cameras) -> tuple[float, float]:
    e = pose_errors(pred, gt, align="first_camera")
    return e["rot_err_deg"]["mean"], e["trans_err"]["mean"]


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


def fit_size(height: int, width: int, long_side: int, patch: int = 14) -> dict[str, Any]:
    """How images of ``height`` x ``width`` are brought to a model that runs at ``long_side``.

    Larger images are scaled down (one factor for both axes) so their longest side is
    ``long_side``; smaller ones keep their size (no upscaling). Then each side is cropped, centred,
    down to a multiple of ``patch`` (at most ``patch - 1`` pixels). Images with a side below 2
    patches, before or after the scaling, are refused with :class:`InputError`.
    Returns {"input", "scaled", "size", "scale", "resized", "cropped", "note"}.
    """
    if min(height, width) < 2 * patch:
        raise InputError(f"the images are {height}x{width} pixels: too small, every side needs at least "
                         f"{2 * patch} pixels (2 patches of {patch}); use larger images")
    s = min(1.0, long_side / max(height, width))
    h1, w1 = (height, width) if s == 1.0 else (max(1, round(height * s)), max(1, round(width * s)))
    if min(h1, w1) < 2 * patch:
        raise InputError(f"the images are {height}x{width} pixels: scaled to the model's {long_side} px they "
                         f"would be {h1}x{w1}, a side below {2 * patch} pixels (2 patches); crop them to a "
                         "less extreme aspect ratio")
    h2, w2 = h1 // patch * patch, w1 // patch * patch
    notes = []
    if s < 1.0:
        notes.append(f"scaled {height}x{width} -> {h1}x{w1} (x{s:.4g}, aspect kept)")
    if (h2, w2) != (h1, w1):
        notes.append(f"centre-cropped {h1}x{w1} -> {h2}x{w2} (sides to multiples of the {patch} px patch)")
    note = (f"images {height}x{width}: " + ", then ".join(notes) + f"; the model runs at a longest side of "
            f"at most {long_side} px") if notes else f"images {height}x{width}: used as they are"
    return {"input": [height, width], "scaled": [h1, w1], "size": [h2, w2], "scale": s,
            "resized": s < 1.0, "cropped": (h2, w2) != (h1, w1), "long_side": long_side, "note": note}


def fit_views(views: Views, backend: Backend) -> tuple[Views, dict[str, Any]]:
    """``views`` at the backend's input size (:func:`fit_size` with its ``process_res`` and patch
    size; backends without them take the views as they are) and the record of what was done."""
    long_side, patch = backend.process_res, backend.patch_size
    if long_side is None or patch is None:
        return views, {"input": [views.height, views.width], "size": [views.height, views.width],
                       "resized": False, "cropped": False, "note": "used as given (backend without a size)"}
    plan = fit_size(views.height, views.width, int(long_side), int(patch))
    (h1, w1), (h2, w2) = plan["scaled"], plan["size"]
    if plan["resized"]:
        views = views.resize(h1, w1)
    if plan["cropped"]:
        views = views.crop((h1 - h2) // 2, (w1 - w2) // 2, h2, w2)
    return views, plan


def reconstruct(views: Views, options: ReconstructOptions | None = None, *,
                backend: Backend | None = None, dist: DistInfo | None = None) -> Reconstruction | None:
    """Run the pipeline on ``views``; cameras are used when ``views.meta["has_cameras"]`` is true
    (as :func:`voxeltto.data.load_input` sets it).

    dist: the ``torchrun`` process group (:func:`voxeltto.core.distributed.init_distributed`), every
    rank calling with the same views and options: a windowed run spreads its windows over the ranks
    (:func:`voxeltto.pipeline.windows.predict_windows`) and rank 0 decodes, renders and returns
    the reconstruction; the other ranks return None. A run of one window runs on rank 0 alone."""
    opt = (options or ReconstructOptions()).validate()
    if dist is not None and dist.enabled and not dist.is_main:
        opt = dataclasses.replace(opt, progress=False)
    _check_views(views)
    timer = StageTimer()
    t_all = time.perf_counter()
    views = select_views(views, opt.max_views)
    posed = bool(views.meta.get("has_cameras", False))
    test: Views | None = None
    if opt.holdout:
        if not posed:
            raise InputError("--holdout needs --cameras: a held-out view is placed by its given camera, and "
                             "an "
                             "unposed run's frame is the model's own")
        views, test = split_holdout(views, opt.holdout)
    if posed and len(views) < 2:
        raise InputError(f"only {len(views)} view with a camera: the given cameras need at least 2 views "
                         "(test-time optimization aligns the model to them); pass more images, or drop "
                         "--cameras for an unposed run in the model's frame")
    if backend is None:
        say(opt.progress, f"loading model (preset {opt.preset or 'default'}) ...")
        with timer("load_model"):
            backend = load_backend(opt.preset, opt.weights, opt.device, route=opt.route)
        if opt.weights is None and (opt.preset or DEFAULT_PRESET) == "tiny":
            print(TINY_NOTE, file=sys.stderr)
    full = views  # at the size given: what the refinement fits
    views, sizing = fit_views(views, backend)
    if sizing["resized"] or sizing["cropped"]:
        say(opt.progress, sizing["note"])
    images = views.images.to(opt.device)
    # the user's masks (reconstruct --masks / --mask-color): masked-out pixels are not lifted, do
    # not vote in the depth-scale fits and are left out of the input-view metrics
    masks = None if views.masks is None else views.masks.to(opt.device)
    mk = {} if masks is None else {"masks": masks}  # backends without masks support stay callable
    tto: dict[str, Any] | None = None
    window = DEFAULT_WINDOW if opt.window is None else opt.window
    windowed: dict[str, Any] | None = None
    pred = None
    windowed_run = bool(window and len(views) > window)
    camera_enc = posed and opt.route == "camera_enc"
    if camera_enc and windowed_run:
        raise ConfigError(f"route camera_enc conditions one VFM pass on all the given cameras and has no "
                          f"windowed form: {len(views)} views exceed windows of {window}; pass --window 0 "
                          "(one pass) or --max-views", param="route", value="camera_enc")
    if dist is not None and dist.enabled and not windowed_run and not dist.is_main:
        return None  # one pass: rank 0 runs it
    if windowed_run:
        wins = plan_windows(len(views), window, opt.overlap)
        ranks = f" over {dist.world_size} ranks" if dist is not None and dist.enabled else ""
        say(opt.progress, f"predicting {len(views)} views at {views.height}x{views.width} in {len(wins)} "
                           f"windows of {window} ({opt.overlap} overlapping){ranks} ...")
        with timer("windows"):
            pred, windowed = predict_windows(backend, images, wins, views.cameras if posed else None,
                                             steps=opt.tto_steps, depth_refine=opt.depth_refine,
                                             progress=opt.progress, max_voxels=DEFAULT_MAX_VOXELS,
                                             dist=dist, masks=masks)
        if pred is None:  # another rank decodes and writes
            return None
        if posed:
            tto = _windowed_tto(windowed, opt.tto_steps)
    else:
        say(opt.progress, f"predicting {len(views)} views at {views.height}x{views.width} ...")
        with timer("predict"):
            if camera_enc:
                pred = backend.predict_posed(images, views.cameras.to(opt.device), **mk)
            elif posed:
                before = backend.predict_cameras(images)  # the head's output is replaced after TTO
            else:
                pred = backend.predict(images, **mk)
                before = _pose_cams(pred)
        if pred is not None:
            _merge(timer, pred.timings_s, "predict")
    camera_block: dict[str, Any] | None = None
    if camera_enc:  # no TTO: the pose errors of the VFM's own cameras under the given ones
        rot, tr = _mean_errors(_pose_cams(pred), views.cameras)
        camera_block = {"rot_err_deg": rot, "trans_err": tr, "align": "first_camera"}
    elif posed and windowed is None:
        gt = views.cameras
        rot0, tr0 = _mean_errors(before, gt)
        say(opt.progress, f"TTO: {opt.tto_steps} steps against the given cameras ...")
        with timer("tto"):
            pred, losses = backend.optimize(images, gt.to(opt.device), opt.tto_steps,
                                            progress=opt.progress, depth_refine=opt.depth_refine, **mk)
        _merge(timer, pred.timings_s, "tto")
        rot1, tr1 = _mean_errors(_pose_cams(pred), gt)
        tto = {"steps": int(opt.tto_steps), "loss": [float(x) for x in losses],
               "rot_err_deg": {"before": rot0, "after": rot1},
               "trans_err": {"before": tr0, "after": tr1}, "align": "first_camera"}
        if pred.tto_choices is not None:
            tto["choices"] = dict(pred.tto_choices)
        if pred.scale_fit is not None:
            tto["depth_scale_fit"] = {k: v for k, v in pred.scale_fit.items() if v is not None}
        if pred.depth_refine is not None:
            tto["depth_refine"] = dict(pred.depth_refine)
        if pred.free_space is not None:
            tto["free_space_filter"] = dict(pred.free_space)
        if pred.tto_log:
            tto["log"] = [{k: v for k, v in r.items() if isinstance(v, int | float)} for r in pred.tto_log]
    assert pred is not None
    g = pred.gaussians.detach().to("cpu", torch.float32)
    cams = pred.cameras.to("cpu", torch.float32)
    say(opt.progress, f"rendering {len(cams)} input views ({len(g)} Gaussians, {opt.renderer}) ...")
    with timer("render"):
        # on the run's device (the renderer's CUDA paths); the maps come back on the CPU
        renders, rdepth, ralpha = render_views(g.to(opt.device), cams.to(opt.device), opt.renderer,
                                               progress=opt.progress)
    metrics = input_metrics(renders, views.images.float().cpu(), None if masks is None else masks.cpu())
    summary: dict[str, Any] = {
        "voxeltto": __version__,
        "backend": backend.name,
        "options": {k: v for k, v in dataclasses.asdict(opt).items() if k != "progress"},
        "frame": "user" if posed else "model",
        "posed": posed,
        "route": opt.route,
        "views": list(views.names),
        "size": [views.height, views.width],
        "sizing": sizing,
        "counts": {"views": len(views), "voxels": int(pred.voxels), "gaussians": len(g)},
        "metrics": {"input views": metrics},
        "metrics_at": {"size": [views.height, views.width],
                       "note": "input views: the scene rendered with the output cameras (cameras.json) at "
                               "the processed size, against the input images resized (and cropped) to it"},
        "timings_s": {},
    }
    if tto is not None:
        summary["tto"] = tto
    if camera_block is not None:
        summary["camera_enc"] = camera_block
    if windowed is not None:
        summary["windows"] = windowed
    if "video" in views.meta:  # the frames kept from a video, with their time stamps
        kept = set(views.names)
        v = views.meta["video"]
        summary["video"] = {**v, "frames": [f for f in v["frames"] if f["name"] in kept]}
    summary["timings_s"] = {**{k: round(v, 4) for k, v in timer.times.items()},
                            "total": round(time.perf_counter() - t_all, 4)}
    if test is not None:
        summary["holdout"] = list(test.names)
    kv = None if pred.gaussian_conf is None else pred.gaussian_conf.detach().float().cpu()
    rec = Reconstruction(views, posed, g, cams, pred.depth.detach().float().cpu(),
                         pred.conf.detach().float().cpu(), renders, rdepth, ralpha, summary, kv)
    if opt.refine:
        rec = refine_reconstruction(rec, full.to("cpu"), opt.refine_settings(), test=test,
                                    keep_partial=opt.keep_partial, progress=opt.progress, device=opt.device,
                                    renderer=opt.renderer)
    elif test is not None:
        m, _, _ = evaluate_views(rec, test, renderer=opt.renderer, progress=opt.progress)
        summary["metrics"]["test views"] = m
        summary["metrics_at"]["test views"] = [test.height, test.width]
    rec.summary["timings_s"]["total"] = round(time.perf_counter() - t_all, 4)
    return rec


def _windowed_tto(windowed: dict[str, Any], steps: int) -> dict[str, Any]:
    """The summary's TTO block of a windowed posed run: per window its own TTO; the errors before
    and after are the means over windows (weighted by the views each lifted) of its first and last
    step, each window in its first camera's frame."""
    ws = windowed["windows"]
    n = sum(w["lifted"] for w in ws)

    def mean(key: str, i: int) -> float | None:
        vals = [(w["tto"][key][i], w["lifted"]) for w in ws if key in w.get("tto", {})]
        return sum(v * k for v, k in vals) / n if vals and n else None

    return {"steps": int(steps), "loss": [], "align": "first_camera, per window",
            "rot_err_deg": {"before": mean("rot_err_deg", 0), "after": mean("rot_err_deg", -1)},
            "trans_err": {"before": mean("trans_err", 0), "after": mean("trans_err", -1)}}


def _merge(timer: StageTimer, sub: dict[str, float], parent: str) -> None:
    for k, v in (sub or {}).items():
        timer.times[f"{parent}.{k}"] = timer.times.get(f"{parent}.{k}", 0.0) + float(v)
