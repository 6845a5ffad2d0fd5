"""The reconstruct pipeline behind ``voxeltto reconstruct`` and ``voxeltto demo``.

    views = load_input("photos/", "transforms.json")          # voxeltto.data
    rec = reconstruct(views, ReconstructOptions(preset="tiny"))
    write_reconstruction(rec, "out/")

Stages: load the model (a :class:`Backend`), predict (VFM -> head -> Gaussians), TTO when
cameras were given, render the input views, then write every output into a staging folder and
move it into place, so a failed run leaves no half-written ``scene.ply``.

Frames: without cameras everything is in the model's frame (first camera = identity, DA3's
scale). With cameras the backend returns Gaussians and cameras in the user's frame and units
(TTO undoes its normalisation), so test views given by the user render in place. Pose errors
are those of :func:`voxeltto.eval.metrics.pose_errors` with ``align="first_camera"`` (each
trajectory in its first camera's frame, unit mean camera-centre distance; errors in the given
cameras' units), averaged over views.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from voxeltto.core import Cameras, Gaussians
from voxeltto.core.errors import InputError
from voxeltto.data.views import Views

__all__ = [
    "Backend", "Prediction", "Reconstruction", "ReconstructOptions", "StageTimer", "available_presets",
    "evaluate_views",
    "check_intrinsics", "check_preset", "check_weights", "fit_size", "fit_views", "load_backend",
    "reconstruct", "render_views", "select_views", "unique_stems", "view_stem", "write_outputs",
    "write_reconstruction",
]


@dataclass
class ReconstructOptions:
    """What ``voxeltto reconstruct`` exposes as flags (see its ``--help``)."""

    preset: str | None = None  # None: the model's default preset (the bundled demo weights)
    weights: str | None = None  # file, folder or hub id; None: the preset's bundled weights
    tto_steps: int = 20
    renderer: str = "V"
    max_views: int | None = None
    device: str = "cpu"
    progress: bool = True
    depth_refine: bool | None = None  # photometric depth refinement after TTO; None: the preset's choice

    def validate(self) -> ReconstructOptions:
        if self.renderer not in ("V", "R"):
            raise ValueError(f"--renderer must be V or R, got {self.renderer!r}")
        if self.tto_steps < 0:
            raise ValueError(f"--tto-steps must be >= 0, got {self.tto_steps}")
        if self.max_views is not None and self.max_views < 1:
            raise ValueError(f"--max-views must be >= 1, got {self.max_views}")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError("--device cuda was asked for but torch sees no CUDA device here; use "
                             "--device cpu (or install a CUDA build of torch, see README.md)")
        if self.device not in ("cpu",) and not self.device.startswith("cuda"):
            raise ValueError(f"--device must be cpu or cuda[:N], got {self.device!r}")
        return self


@dataclass
class Prediction:
    """What a backend predicts for N views of size H x W.

    gaussians: the scene; cameras: (N) predicted cameras in the same frame as ``gaussians``;
    depth: (N, H, W) camera z; conf: (N, H, W) depth confidence (DA3: >= 1); voxels: occupied
    voxel count; timings_s: optional finer per-stage times (added to the run's); pose_cameras:
    the cameras the model itself predicts, compared with given cameras for the pose errors (with
    given cameras the outputs use those, so ``cameras`` would show no error).
    """

    gaussians: Gaussians
    cameras: Cameras
    depth: Tensor
    conf: Tensor
    voxels: int
    timings_s: dict[str, float] = field(default_factory=dict)
    pose_cameras: Cameras | None = None  # the cameras the model predicts (pose errors); None: cameras
    tto_log: list[dict] | None = None  # per TTO step: loss, rot_err_deg, trans_err (the TTO's own log)
    scale_fit: dict | None = None  # the depth-scale fit to the given cameras (voxeltto.tto.scale)
    depth_refine: dict | None = None  # the photometric depth refinement's report (voxeltto.tto.refine)
    free_space: dict | None = None  # the free-space filter's report (voxeltto.tto.refine)


class Backend(Protocol):
    """The model as the pipeline uses it; :func:`load_backend` returns the real one."""

    name: str

    def predict(self, images: Tensor) -> Prediction:
        """Unposed: images (N, 3, H, W) in [0, 1] -> prediction in the model's frame."""
        ...

    def optimize(self, images: Tensor, cameras: Cameras, steps: int, *, progress: bool = True,
                 depth_refine: bool | None = None) -> tuple[Prediction, list[float]]:
        """TTO against ``cameras`` for ``steps`` steps (0: alignment only). Returns the
        prediction in the cameras' frame and units, and the loss of every step.
        ``depth_refine`` overrides the preset's ``TTOConfig.depth_refine`` (None: keep it)."""
        ...


@dataclass
class Reconstruction:
    """A finished run: inputs as used, outputs in the output frame, and the summary."""

    views: Views
    posed: bool
    gaussians: Gaussians
    cameras: Cameras
    depth: Tensor
    conf: Tensor
    renders: Tensor
    render_depth: Tensor
    render_alpha: Tensor
    summary: dict[str, Any]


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


def _say(progress: bool, msg: str) -> None:
    if progress:
        print(msg, file=sys.stderr, flush=True)


def select_views(views: Views, max_views: int | None) -> Views:
    """At most ``max_views`` views, evenly spaced in input order (first and last kept)."""
    if max_views is None or len(views) <= max_views:
        return views
    if max_views == 1:
        return views.select([0])
    idx = np.unique(np.round(np.linspace(0, len(views) - 1, max_views)).astype(int))
    return views.select(idx.tolist())


def view_stem(name: str) -> str:
    """A file stem for a view name ("sub/dir/img 01.png" -> "sub__dir__img_01")."""
    stem = Path(name).with_suffix("").as_posix() if Path(name).suffix else name
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in stem.replace("/", "__"))
    return safe.strip(".") or "view"


def render_views(gaussians: Gaussians, cameras: Cameras, mode: str = "V", *,
                 progress: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """RGB (N, 3, H, W), depth (N, H, W) camera z (0 = invalid) and alpha (N, H, W), one view at a
    time so memory stays bounded by one image."""
    from tqdm import tqdm

    from voxeltto.render import render

    rgb, depth, alpha = [], [], []
    with torch.no_grad():
        for i in tqdm(range(len(cameras)), desc=f"render ({mode})", disable=not progress, leave=False):
            out = render(gaussians, cameras[i], mode=mode)
            rgb.append(out.rgb.clamp(0, 1).float().cpu())
            d = out.depth
            if out.valid is not None:
                d = torch.where(out.valid, d, torch.zeros_like(d))
            depth.append(d.float().cpu())
            alpha.append(out.alpha.float().cpu())
    return torch.cat(rgb), torch.cat(depth), torch.cat(alpha)


def _pose_cams(p: Prediction) -> Cameras:
    return p.pose_cameras if p.pose_cameras is not None else p.cameras


def _mean_errors(pred: Cameras, gt: Cameras) -> tuple[float, float]:
    from voxeltto.eval.metrics import pose_errors

    e = pose_errors(pred, gt, align="first_camera")
    return e["rot_err_deg"]["mean"], e["trans_err"]["mean"]


def _check_views(views: Views) -> None:
    if len(views) == 0:
        raise ValueError("no input views")
    if not torch.isfinite(views.images).all():
        raise ValueError("input images contain NaN or infinite values")
    if views.meta.get("has_cameras", True):
        c = views.cameras
        bad = [views.names[i] for i in range(len(views))
               if not (torch.isfinite(c.w2c[i]).all() and torch.isfinite(c.K[i]).all())]
        if bad:
            raise ValueError(f"cameras of view(s) {bad[:5]} contain NaN or infinite values; "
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


def fit_views(views: Views, backend: Any) -> tuple[Views, dict[str, Any]]:
    """``views`` at the backend's input size (:func:`fit_size` with its ``process_res`` and patch
    size; backends without them take the views as they are) and the record of what was done."""
    long_side = getattr(backend, "process_res", None)
    patch = getattr(backend, "patch_size", None)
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
                backend: Backend | None = None) -> Reconstruction:
    """Run the pipeline on ``views``; cameras are used when ``views.meta["has_cameras"]`` is true
    (as :func:`voxeltto.data.load_input` sets it)."""
    opt = (options or ReconstructOptions()).validate()
    _check_views(views)
    timer = StageTimer()
    t_all = time.perf_counter()
    views = select_views(views, opt.max_views)
    posed = bool(views.meta.get("has_cameras", False))
    if posed and len(views) < 2:
        raise InputError(f"only {len(views)} view with a camera: the given cameras need at least 2 views "
                         "(test-time optimization aligns the model to them); pass more images, or drop "
                         "--cameras for an unposed run in the model's frame")
    if backend is None:
        _say(opt.progress, f"loading model (preset {opt.preset or 'default'}) ...")
        with timer("load_model"):
            backend = load_backend(opt.preset, opt.weights, opt.device)
        if opt.weights is None and (opt.preset or DEFAULT_PRESET) == "tiny":
            print(TINY_NOTE, file=sys.stderr)
    views, sizing = fit_views(views, backend)
    if sizing["resized"] or sizing["cropped"]:
        _say(opt.progress, sizing["note"])
    images = views.images.to(opt.device)
    tto: dict[str, Any] | None = None
    _say(opt.progress, f"predicting {len(views)} views at {views.height}x{views.width} ...")
    pred = None
    with timer("predict"):
        if posed and hasattr(backend, "predict_cameras"):
            before = backend.predict_cameras(images)  # the head's output is replaced after TTO
        else:
            pred = backend.predict(images)
            before = _pose_cams(pred)
    if pred is not None:
        _merge(timer, pred.timings_s, "predict")
    if posed:
        gt = views.cameras
        rot0, tr0 = _mean_errors(before, gt)
        _say(opt.progress, f"TTO: {opt.tto_steps} steps against the given cameras ...")
        with timer("tto"):
            # only when asked: backends without the refinement keep working with the default
            kw = {} if opt.depth_refine is None else {"depth_refine": opt.depth_refine}
            pred, losses = backend.optimize(images, gt.to(opt.device), opt.tto_steps,
                                            progress=opt.progress, **kw)
        _merge(timer, pred.timings_s, "tto")
        rot1, tr1 = _mean_errors(_pose_cams(pred), gt)
        tto = {"steps": int(opt.tto_steps), "loss": [float(x) for x in losses],
               "rot_err_deg": {"before": rot0, "after": rot1},
               "trans_err": {"before": tr0, "after": tr1}, "align": "first_camera"}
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
    _say(opt.progress, f"rendering {len(cams)} input views ({len(g)} Gaussians, {opt.renderer}) ...")
    with timer("render"):
        # on the run's device (the renderer's CUDA paths); the maps come back on the CPU
        renders, rdepth, ralpha = render_views(g.to(opt.device), cams.to(opt.device), opt.renderer,
                                               progress=opt.progress)
    metrics = _input_metrics(renders, views.images.float().cpu())
    from voxeltto import __version__

    summary: dict[str, Any] = {
        "voxeltto": __version__,
        "backend": getattr(backend, "name", type(backend).__name__),
        "options": {k: v for k, v in dataclasses.asdict(opt).items() if k != "progress"},
        "frame": "user" if posed else "model",
        "posed": posed,
        "views": list(views.names),
        "size": [views.height, views.width],
        "sizing": sizing,
        "counts": {"views": len(views), "voxels": int(pred.voxels), "gaussians": len(g)},
        "metrics": {"input views": metrics},
        "timings_s": {},
    }
    if tto is not None:
        summary["tto"] = tto
    summary["timings_s"] = {**{k: round(v, 4) for k, v in timer.times.items()},
                            "total": round(time.perf_counter() - t_all, 4)}
    return Reconstruction(views, posed, g, cams, pred.depth.detach().float().cpu(),
                          pred.conf.detach().float().cpu(), renders, rdepth, ralpha, summary)


def _merge(timer: StageTimer, sub: dict[str, float], parent: str) -> None:
    for k, v in (sub or {}).items():
        timer.times[f"{parent}.{k}"] = timer.times.get(f"{parent}.{k}", 0.0) + float(v)


def _input_metrics(renders: Tensor, images: Tensor) -> dict[str, float]:
    from voxeltto.eval.metrics import psnr, ssim

    out = {"PSNR": float(psnr(renders, images, reduction="mean"))}
    if min(images.shape[-2:]) >= 11:
        out["SSIM"] = float(ssim(renders, images, reduction="mean"))
    return out


def evaluate_views(rec: Reconstruction, test: Views, *, input_cameras: Cameras | None = None,
                   renderer: str = "V", progress: bool = False) -> tuple[dict[str, float], Tensor, Tensor]:
    """Render ``test`` views (cameras in the user's frame) from ``rec`` and score them.

    Posed runs are already in the user's frame. An unposed run is in the model's frame: give the
    user-frame cameras of its input views as ``input_cameras`` and the test cameras are mapped
    into the model's frame with the first-camera alignment of the input trajectories (the TTO
    convention), rendered depth mapped back to user units. Returns ({"PSNR", "SSIM", and with
    ground-truth depth "AbsRel", "delta_1.25"}, renders (T, 3, H, W), depth (T, H, W) user units).
    """
    from voxeltto.eval.metrics import align_poses, depth_metrics, rgb_metrics

    cams, s = test.cameras, 1.0
    if not rec.posed:
        if input_cameras is None:
            raise ValueError("an unposed reconstruction is in the model's frame: pass input_cameras "
                             "(the user-frame cameras of its input views) to place the test views")
        _, sim = align_poses(rec.cameras, input_cameras, "first_camera")  # model -> user
        cams = Cameras(sim.inverse().apply_w2c(cams.w2c.double()).float(), cams.K, cams.height, cams.width)
        s = float(sim.s)
    renders, depth, _ = render_views(rec.gaussians, cams, renderer, progress=progress)
    depth = depth * s
    m = rgb_metrics(renders, test.images.float().cpu())["mean"]
    out = {"PSNR": float(m["psnr"]), "SSIM": float(m["ssim"])}
    if test.depths is not None:
        d = depth_metrics(depth, test.depths.float().cpu())
        out.update({"AbsRel": float(d["abs_rel"]), "delta_1.25": float(d["delta_1.25"])})
    return out, renders, depth


# ------------------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------------------
def _json_default(o):
    if isinstance(o, Tensor):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def _finite(x: Any) -> Any:
    """JSON has no NaN/inf: write them as null (and say so by their absence)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def write_reconstruction(rec: Reconstruction, out_dir: str | Path, *, report: bool = True,
                         progress: bool = True, report_extra: dict[str, Any] | None = None,
                         inputs: list[str | Path] | tuple = ()) -> dict[str, str]:
    """Write every output of ``rec`` as the folder ``out_dir`` (see ``voxeltto reconstruct --help``).

    report_extra: more keyword arguments of :func:`voxeltto.report.build_report` (e.g. the demo's
    ``test_gt``, ``test_renders``, ``test_names``, ``metrics``, ``title``). inputs: the run's
    input paths, which ``out_dir`` must not be or hold.

    ``out_dir`` must be missing, empty or a previous output (:func:`voxeltto.io.outdir.check_output_dir`,
    which callers should also run before computing). Everything is written into a hidden sibling
    folder and swapped in as a whole (:func:`voxeltto.io.outdir.staged_output`): on failure or an
    interrupt the previous output stays as it was. Returns {what: path}.
    """
    from voxeltto.io.outdir import staged_output

    _say(progress, f"writing outputs to {out_dir} ...")
    with staged_output(out_dir, inputs=inputs) as stage:
        files = write_outputs(rec, stage, report=report, progress=progress, report_extra=report_extra)
    out = Path(out_dir)
    return {k: str(out / v) for k, v in files.items()}


def write_outputs(rec: Reconstruction, folder: Path, *, report: bool = True, progress: bool = True,
                  report_extra: dict[str, Any] | None = None) -> dict[str, str]:
    """Write the outputs of ``rec`` into the existing empty ``folder`` (a staging folder);
    returns {what: name inside it}."""
    from tqdm import tqdm

    from voxeltto.cli.media import colorize_depth, save_png
    from voxeltto.io import colmap as colmap_io

    stage = Path(folder)
    t0 = time.perf_counter()
    stems = unique_stems(rec.views.names)
    _write_scene_ply(stage / "scene.ply", rec.gaussians)
    _write_cameras_json(stage / "cameras.json", rec.cameras, list(rec.views.names))
    model = colmap_io.cameras_to_model(rec.cameras.to(dtype=torch.float64), list(rec.views.names))
    colmap_io.write_model(model, stage / "colmap", binary=False)
    for sub in ("depth", "conf", "renders"):
        (stage / sub).mkdir()
    for i in tqdm(range(len(rec.views)), desc="write", disable=not progress, leave=False):
        s = stems[i]
        np.save(stage / "depth" / f"{s}.npy", rec.depth[i].numpy().astype(np.float32))
        save_png(stage / "depth" / f"{s}.png", colorize_depth(rec.depth[i]))
        np.save(stage / "conf" / f"{s}.npy", rec.conf[i].numpy().astype(np.float32))
        c = rec.conf[i]
        save_png(stage / "conf" / f"{s}.png", colorize_depth(1.0 / c.clamp_min(1e-6), lo=0.0, hi=1.0))
        save_png(stage / "renders" / f"{s}.png", rec.renders[i])
        np.save(stage / "renders" / f"{s}_depth.npy", rec.render_depth[i].numpy().astype(np.float32))
    files = {"scene": "scene.ply", "cameras": "cameras.json", "colmap": "colmap", "depth": "depth",
             "conf": "conf", "renders": "renders", "summary": "summary.json"}
    if report:
        from voxeltto.report import write_report

        kw = {"inputs": rec.views.images, "renders": rec.renders, "depths": rec.depth,
              "names": list(rec.views.names), **(report_extra or {})}
        write_report(stage / "report.html", rec.summary, **kw)
        files["report"] = "report.html"
    rec.summary["timings_s"]["write"] = round(time.perf_counter() - t0, 4)
    rec.summary["files"] = files
    from voxeltto.io.atomic import atomic_write_text

    text = json.dumps(_finite(rec.summary), indent=2, default=_json_default)
    atomic_write_text(stage / "summary.json", text)
    return files


def unique_stems(names: list[str]) -> list[str]:
    """:func:`view_stem` of every name, made unique with ``_1``, ``_2`` ... suffixes."""
    seen: dict[str, int] = {}
    out = []
    for n in names:
        s = view_stem(n)
        k = seen.get(s, 0)
        seen[s] = k + 1
        out.append(s if k == 0 else f"{s}_{k}")
    return out


def _write_scene_ply(path: Path, g: Gaussians) -> None:
    from voxeltto.cli.scene_io import write_ply

    write_ply(path, g)


def _write_cameras_json(path: Path, cameras: Cameras, names: list[str]) -> None:
    from voxeltto.cli.scene_io import save_cameras_json

    save_cameras_json(path, cameras, names)


# ------------------------------------------------------------------------------------------------
# the model
# ------------------------------------------------------------------------------------------------
def available_presets() -> dict[str, str]:
    """{preset: "model" | "vfm"}: the assembled-model presets and the bare VFM presets."""
    out: dict[str, str] = {}
    try:
        from voxeltto.vfm import DA3Config

        out.update({n: "vfm" for n in DA3Config.presets()})
    except ImportError:
        pass
    try:
        from voxeltto.model import VoxelTTOConfig  # type: ignore[attr-defined]

        out.update({n: "model" for n in VoxelTTOConfig.presets()})
    except ImportError:
        pass
    return out


def check_preset(preset: str | None) -> None:
    if preset is None:
        return
    presets = available_presets()
    if preset not in presets:
        raise ValueError(f"unknown preset {preset!r}; available: {', '.join(sorted(presets)) or '(none)'} "
                         "(see `voxeltto info --preset NAME`)")


def check_weights(weights: str | None, preset: str | None) -> None:
    """A --weights value must be an existing file/folder or look like a hub id (owner/name)."""
    if weights is None or weights == "random":
        return
    p = Path(weights).expanduser()
    text = str(weights)
    looks_like_hub = text.count("/") == 1 and not text.startswith((".", "/", "~")) and not p.suffix
    if not p.exists() and not looks_like_hub:
        raise FileNotFoundError(f"weights not found: {weights}. {_weights_hint(preset)}")


BUNDLED_WEIGHTS = Path(__file__).resolve().parent / "assets" / "weights"
DEFAULT_PRESET = "tiny"


TINY_NOTE = ("note: the bundled 'tiny' weights are a demo model trained on synthetic procedural scenes at "
             "56x84; for real photos download a DA3 checkpoint and pass --preset da3-base --weights "
             "checkpoints/da3-base (README, Weights)")


def bundled_weights(preset: str) -> Path:
    """Where the weights shipped with the package for ``preset`` live (``<preset>.safetensors``)."""
    return BUNDLED_WEIGHTS / f"{preset}.safetensors"


def load_backend(preset: str | None, weights: str | None, device: str = "cpu") -> Backend:
    """The VoxelTTO model for ``preset`` (default ``tiny``) with ``weights``.

    weights: None = the bundled weights of the preset; ``"random"`` = untrained (seeded; for smoke
    tests only); a ``.safetensors`` file holding the whole model (keys ``vfm.*``/``head.*``), the
    head only (a training checkpoint's ``weights.safetensors``) or a DA3 checkpoint (VFM only); a
    training checkpoint folder; a DA3 folder (config.json + model.safetensors) or hub id. Parts
    not covered by the weights stay untrained and a warning says so. Unknown presets and missing
    weights raise ``ValueError`` / ``FileNotFoundError`` saying what to pass or download.
    """
    preset = preset or DEFAULT_PRESET
    check_preset(preset)
    check_weights(weights, preset)
    from voxeltto.model import VoxelTTO, VoxelTTOConfig

    if preset not in VoxelTTOConfig.presets():
        raise ValueError(f"preset {preset!r} is a bare VFM; reconstruct needs a model preset: "
                         f"{', '.join(VoxelTTOConfig.presets())}")
    torch.manual_seed(0)  # untrained parts are deterministic
    model = VoxelTTO(VoxelTTOConfig.preset(preset))
    if weights is None:
        path = bundled_weights(preset)
        if not path.is_file():
            raise FileNotFoundError(f"no bundled weights for preset {preset!r} (expected {path}). "
                                    f"{_weights_hint(preset)} Or pass --weights random for an untrained "
                                    "model (smoke tests only).")
        weights = str(path)
    if weights == "random":
        print("warning: --weights random: the model is untrained; outputs are meaningless", file=sys.stderr)
    else:
        for part in load_model_weights(model, weights):
            print(f"warning: {weights} has no weights for the {part}; it stays untrained", file=sys.stderr)
    return VoxelTTOBackend(model.to(device).eval(), device)


def load_model_weights(model, weights: str) -> list[str]:
    """Load ``weights`` into a VoxelTTO; returns the parts ("VFM", "head") left untrained."""
    from safetensors.torch import load_file

    from voxeltto.vfm.checkpoint import load_state_dict_file, resolve_checkpoint

    p = Path(weights).expanduser()
    if p.is_dir() and not (p / "weights.safetensors").is_file():  # a run or checkpoints folder
        from voxeltto.train.checkpoint import latest_checkpoint

        for root in (p, p / "checkpoints"):
            found = latest_checkpoint(root)
            if found is not None:
                p = found
                break
    if p.is_dir() and (p / "weights.safetensors").is_file():  # one training checkpoint
        p = p / "weights.safetensors"
    if p.is_file() and p.suffix == ".safetensors":
        from voxeltto.core.errors import WeightsError
        from voxeltto.vfm.checkpoint import pickle_message

        try:
            sd = load_file(str(p))
        except Exception as e:
            raise WeightsError(pickle_message(p) or f"{p}: not a readable safetensors file ({e})") from None
        keys = set(sd)
        if keys and all(k.startswith(("vfm.", "head.")) for k in keys):
            _strict_load(model, sd, p, allow_missing=("vfm.", "head."))
            have = {k.split(".", 1)[0] for k in keys}
            return [name for pre, name in (("vfm", "VFM"), ("head", "head")) if pre not in have]
        if keys <= set(model.head.state_dict()):
            _strict_load(model.head, sd, p)
            return ["VFM"]
    w, _ = resolve_checkpoint(p if p.exists() else weights)
    load_state_dict_file(model.vfm, w, strict=True)
    return ["head"]


def _strict_load(module, sd: dict, path: Path, allow_missing: tuple[str, ...] = ()) -> None:
    own = module.state_dict()
    unexpected = sorted(set(sd) - set(own))
    shapes = sorted(k for k in set(sd) & set(own) if sd[k].shape != own[k].shape)
    present = {k.split(".", 1)[0] + "." for k in sd}
    missing = sorted(k for k in set(own) - set(sd) if not (k.startswith(allow_missing)
                                                          and k.split(".", 1)[0] + "." not in present))
    if unexpected or shapes or missing:
        raise ValueError(f"{path} does not match this preset: {len(missing)} missing, {len(unexpected)} "
                         f"unexpected, {len(shapes)} wrong-shape tensors (e.g. "
                         f"{(missing + unexpected + shapes)[:3]}); pass --preset matching the weights")
    module.load_state_dict(sd, strict=False)


class VoxelTTOBackend:
    """:class:`Backend` of the real model (:class:`voxeltto.model.VoxelTTO`) and TTO."""

    name = "voxeltto"

    def __init__(self, model, device: str = "cpu", process_res: int | None = None) -> None:
        self.model = model
        self.device = device
        # the longest image side the model runs at: the preset's (VoxelTTOConfig.process_res)
        self.process_res = int(process_res or getattr(model.cfg, "process_res", 504))
        self.patch_size = int(model.cfg.vfm.patch_size)

    def process_size(self, height: int, width: int) -> tuple[int, int]:
        """The model's input size for ``height`` x ``width`` images (:func:`fit_size`)."""
        return tuple(fit_size(height, width, self.process_res, self.patch_size)["size"])

    def _prediction(self, out, pose_cams: Cameras | None = None) -> Prediction:
        s = float(out.normalization.s)
        return Prediction(out.gaussians_user().detach(), out.cameras_user(), (out.depth / s).detach(),
                          out.vfm.depth_conf[0].detach(), voxels=len(out.voxels),
                          pose_cameras=pose_cams if pose_cams is not None else out.vfm.cameras(0))

    def predict(self, images: Tensor) -> Prediction:
        with torch.no_grad():
            out = self.model(images.to(self.device))
        return self._prediction(out)

    def predict_cameras(self, images: Tensor) -> Cameras:
        """The frozen VFM's cameras alone (the "before TTO" poses), without the head."""
        with torch.no_grad():
            out, _, _, _ = self.model.run_vfm(images.to(self.device))
        return out.cameras(0)

    def optimize(self, images: Tensor, cameras: Cameras, steps: int, *, progress: bool = True,
                 depth_refine: bool | None = None) -> tuple[Prediction, list[float]]:
        """:func:`voxeltto.tto.run_tto` on the frozen VFM (0 steps: alignment only), then the voxel
        head on the adapted prediction; everything in the cameras' frame and units."""
        from voxeltto.head.normalize import gaussians_to_user
        from voxeltto.tto import TTOConfig, run_tto

        images = images.to(self.device)
        cfg = getattr(self.model.cfg, "tto", None) or TTOConfig()
        cfg = cfg.replace(steps=int(steps), progress=progress)
        if depth_refine is not None:
            cfg = cfg.replace(depth_refine=bool(depth_refine))
        res = run_tto(self.model.vfm, images, cameras.to(self.device), cfg=cfg)
        cams_u, depth_u = res.lift_inputs()
        cams_h, depth_h = res.head_inputs()
        with torch.no_grad():
            feats = [p[0] for p, _ in res.output.feats]
            h = self.model.head(feats, images, depth_h, res.conf, cams_h)
        g = gaussians_to_user(h.decoded.gaussians, res.user_to_head).detach()
        if res.adapters is not None:
            from voxeltto.vfm.lora import disable_lora

            disable_lora(self.model.vfm)  # this scene's adapters must not shape the next prediction
        pred = Prediction(g, cams_u, depth_u.detach(), res.conf.detach(), voxels=len(h.voxels),
                          pose_cameras=res.cameras_user, tto_log=list(res.history), scale_fit=res.scale_fit,
                          depth_refine=res.depth_refine, free_space=res.free_space)
        return pred, [float(r["loss"]) for r in res.history]


def _weights_hint(preset: str | None) -> str:
    try:
        from voxeltto.vfm.checkpoint import _download_hint

        hint = _download_hint(preset if preset and preset.startswith("da3-") else None)
    except Exception:
        hint = ("download a Depth Anything 3 checkpoint (config.json + model.safetensors) and pass its "
                "folder")
    return f"Pass --weights FILE_OR_FOLDER or a hub id; {hint}; or omit --weights to use the bundled weights."
