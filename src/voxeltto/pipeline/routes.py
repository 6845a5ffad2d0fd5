"""The routes of :func:`voxeltto.pipeline.reconstruct`: how the scene is predicted from the views.

Each route is a function of one :class:`RouteInput` that returns one :class:`RouteResult` (the
prediction in the output frame, and the blocks it adds to ``summary.json``); :func:`choose_route`
picks it, :data:`ROUTE_RUNS` names them:

* ``unposed``: the model alone; its frame (first camera = identity, DA3's scale) is the output's;
* ``posed``: TTO against the given cameras (:meth:`Backend.optimize`), the output in their frame
  and units. The ``default`` and ``paper`` routes of :class:`ReconstructOptions` both run here:
  the backend carries the route's TTO settings (:data:`voxeltto.tto.PAPER_CHOICES` for ``paper``);
* ``camera_enc``: no TTO, the VFM conditioned on the given cameras (DA3's camera encoder);
* ``windows``: more views than one window holds, posed or unposed (:mod:`.windows`).

Pose errors are :func:`voxeltto.metrics.pose_errors` with ``align="first_camera"``, the means
over views.
"""

from __future__ import annotations

import contextlib
import tempfile
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from torch import Tensor

from voxeltto.core import Cameras
from voxeltto.core.distributed import DistInfo
from voxeltto.core.errors import ConfigError, VoxelTTOWarning
from voxeltto.core.timing import StageTimer
from voxeltto.data.views import Views
from voxeltto.metrics import pose_errors

from .backend import Backend, Prediction, say
from .options import ReconstructOptions
from .windows import DEFAULT_MAX_VOXELS, DEFAULT_WINDOW, plan_windows, predict_windows

__all__ = ["ROUTE_RUNS", "RouteInput", "RouteResult", "choose_route"]


@dataclass
class RouteInput:
    """What every route is given: the views at the processed size, their images (and the user's
    masks, or None) on the run's device, the options, the timer and the process group."""

    backend: Backend
    views: Views
    images: Tensor
    masks: Tensor | None
    posed: bool
    opt: ReconstructOptions
    timer: StageTimer
    dist: DistInfo | None = None

    @property
    def mask_kw(self) -> dict[str, Tensor]:
        """``masks=`` only when the user gave masks (backends without masks stay callable)."""
        return {} if self.masks is None else {"masks": self.masks}

    def announce(self) -> None:
        v = self.views
        say(self.opt.progress, f"predicting {len(v)} views at {v.height}x{v.width} ...")


@dataclass
class RouteResult:
    """A route's prediction and its summary blocks (None: the route has none)."""

    pred: Prediction
    tto: dict[str, Any] | None = None
    camera_enc: dict[str, Any] | None = None
    windows: dict[str, Any] | None = None


def _pose_cams(p: Prediction) -> Cameras:
    return p.pose_cameras if p.pose_cameras is not None else p.cameras


def _mean_errors(pred: Cameras, gt: Cameras) -> tuple[float, float]:
    e = pose_errors(pred, gt, align="first_camera")
    return e["rot_err_deg"]["mean"], e["trans_err"]["mean"]


def run_unposed(inp: RouteInput) -> RouteResult:
    inp.announce()
    with inp.timer("predict"):
        pred = inp.backend.predict(inp.images, **inp.mask_kw)
    inp.timer.merge(pred.timings_s, "predict")
    return RouteResult(pred)


def run_camera_enc(inp: RouteInput) -> RouteResult:
    inp.announce()
    with inp.timer("predict"):
        pred = inp.backend.predict_posed(inp.images, inp.views.cameras.to(inp.opt.device), **inp.mask_kw)
    inp.timer.merge(pred.timings_s, "predict")
    rot, tr = _mean_errors(_pose_cams(pred), inp.views.cameras)  # the VFM's own cameras, no TTO
    return RouteResult(pred, camera_enc={"rot_err_deg": rot, "trans_err": tr, "align": "first_camera"})


def run_posed(inp: RouteInput) -> RouteResult:
    opt, gt = inp.opt, inp.views.cameras
    inp.announce()
    with inp.timer("predict"):
        before = inp.backend.predict_cameras(inp.images)  # the head's output is replaced after TTO
    rot0, tr0 = _mean_errors(before, gt)
    say(opt.progress, f"TTO: {opt.tto_steps} steps against the given cameras ...")
    with inp.timer("tto"):
        pred, losses = inp.backend.optimize(inp.images, gt.to(opt.device), opt.tto_steps,
                                            progress=opt.progress, depth_refine=opt.depth_refine,
                                            **inp.mask_kw)
    inp.timer.merge(pred.timings_s, "tto")
    rot1, tr1 = _mean_errors(_pose_cams(pred), gt)
    tto = {"steps": int(opt.tto_steps), "loss": [float(x) for x in losses],
           "rot_err_deg": {"before": rot0, "after": rot1},
           "trans_err": {"before": tr0, "after": tr1}, "align": "first_camera"}
    if pred.tto_choices is not None:
        tto["choices"] = dict(pred.tto_choices)
    if pred.scale_fit is not None:
        tto["depth_scale_fit"] = {k: v for k, v in pred.scale_fit.items() if v is not None}
    for key, value in (("depth_refine", pred.depth_refine), ("free_space_filter", pred.free_space)):
        if value is not None:
            tto[key] = dict(value)
    if pred.tto_log:
        tto["log"] = [{k: v for k, v in r.items() if isinstance(v, int | float)} for r in pred.tto_log]
    return RouteResult(pred, tto=tto)


def run_windows(inp: RouteInput) -> RouteResult | None:
    """The windowed route; None on the ranks other than 0 (rank 0 decodes and writes)."""
    opt, views, dist = inp.opt, inp.views, inp.dist
    window = DEFAULT_WINDOW if opt.window is None else opt.window
    wins = plan_windows(len(views), window, opt.overlap)
    ranks = f" over {dist.world_size} ranks" if dist is not None and dist.enabled else ""
    say(opt.progress, f"predicting {len(views)} views at {views.height}x{views.width} in {len(wins)} "
                      f"windows of {window} ({opt.overlap} overlapping){ranks} ...")
    with inp.timer("windows"), contextlib.ExitStack() as stack:
        spill = None
        if opt.out_of_core:  # a token-named folder of this run's, removed when the block ends
            spill = stack.enter_context(tempfile.TemporaryDirectory(prefix="voxeltto-spill-"))
        pred, report = predict_windows(inp.backend, inp.images, wins, views.cameras if inp.posed else None,
                                       steps=opt.tto_steps, depth_refine=opt.depth_refine,
                                       progress=opt.progress, max_voxels=DEFAULT_MAX_VOXELS, dist=dist,
                                       masks=inp.masks, spill=spill)
        if pred is not None:
            pred = pred.loaded()  # the outputs take the scene in memory (the spill folder goes now)
    if pred is None:
        return None
    tto = _windowed_tto(report, opt.tto_steps) if inp.posed else None
    return RouteResult(pred, tto=tto, windows=report)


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


ROUTE_RUNS: dict[str, Callable[[RouteInput], RouteResult | None]] = {
    "unposed": run_unposed, "posed": run_posed, "camera_enc": run_camera_enc, "windows": run_windows,
}


def choose_route(inp: RouteInput) -> str:
    """The key of :data:`ROUTE_RUNS` for these views and options (:class:`ConfigError` for the
    camera-encoder route over more views than one window)."""
    opt, n = inp.opt, len(inp.views)
    window = DEFAULT_WINDOW if opt.window is None else opt.window
    windowed = bool(window and n > window)
    if inp.posed and opt.route == "camera_enc":
        if windowed:
            raise ConfigError(f"route camera_enc conditions one VFM pass on all the given cameras and has no "
                              f"windowed form: {n} views exceed windows of {window}; pass --window 0 (one "
                              "pass) or --max-views", param="route", value="camera_enc")
        return "camera_enc"
    if windowed:
        return "windows"
    if opt.out_of_core:
        warnings.warn(f"--out-of-core applies to windowed runs; these {n} views run in one pass (windows of "
                      f"{window}), in memory", VoxelTTOWarning, stacklevel=2)
    return "posed" if inp.posed else "unposed"
