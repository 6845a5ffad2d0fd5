"""Evaluation protocols: input-view and test-view RGB-D novel-view synthesis, with and without TTO.

One scene's frames are split into *context* views (the model's input) and held-out *test* views
(:func:`select_frames`, seeded and per dataset, see :data:`FRAME_SELECTION` and
``docs/evaluation.md``). A *setting* is how the scene is reconstructed from the context views:

* ``no-tto``: the feed-forward prediction from the images alone (model frame, DA3 scale). The
  given context cameras are only used afterwards: the Umeyama Sim(3) from the predicted to the
  given context camera centres (first-camera alignment below 3 views) maps every given camera
  into the model frame for rendering, and its scale maps rendered depth to ground-truth units
  (``depth_scale="umeyama"``) unless ``depth_scale="median"`` asks for per-protocol median
  scaling. Pose errors use the same alignment.
* ``tto`` (``steps`` > 0, or 0 = first-camera alignment only): :meth:`Backend.optimize` against
  the given context cameras; the scene is then in the given cameras' frame and units, so given
  cameras render in place and depth is compared with no scale (``"none"``). Pose errors use the
  first-camera alignment (:func:`voxeltto.metrics.pose_errors`).

Protocols, both rendered at the *given* cameras (mapped as above) with the same renderer:

* ``input``: the context views themselves (reconstruction fidelity);
* ``test``: the held-out views (novel-view synthesis).

Protocols of the whole evaluation (:data:`PROTOCOLS`, ``voxeltto eval --protocol``):

* ``default``: as above; the no-TTO pose table row and its mapping use Umeyama Sim(3), the TTO rows
  the first camera.
* ``paper``: the paper's route and tables. The model's TTO config gets
  :data:`voxeltto.tto.config.PAPER_CHOICES` (:func:`paper_overrides`); each row uses the alignment
  the paper states for it (:data:`voxeltto.eval.notes.PAPER_ALIGN_NOTE`): "w/o TTO" the Umeyama
  Sim(3) on the camera centres alone (``no_tto_align="umeyama"``, § Preliminaries and
  Challenges), TTO rows the first-camera frame of the TTO loss; the no-TTO setting, "w/o TTO", is
  the frozen VFM's prediction (``tto_steps`` None, never "0 TTO steps"), also at iteration 0 of the sweep;
  the model runs at a longest side of :data:`PAPER_PROCESS_RES` = 518 px (the paper's 518^2).

Per view: PSNR, SSIM, LPIPS-VGG (when its weights load; otherwise ``None`` plus the reason,
never 0) on the whole image; depth RMSE (x ``rmse_factor``: metres -> cm for metric datasets),
AbsRel and delta < 1.05 / 1.10 / 1.25 of the rendered depth on valid ground-truth pixels
(:func:`voxeltto.metrics.depth_metrics`; pixels the render leaves empty count as failures),
plus ``coverage`` = fraction of valid ground-truth pixels the render covers.
"""

from __future__ import annotations

import time
import typing
import zlib
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from voxeltto.core import Cameras
from voxeltto.core.config import Config
from voxeltto.core.errors import ConfigError, InputError
from voxeltto.core.geometry import Sim3
from voxeltto.data.views import Views
from voxeltto.metrics import align_poses, depth_metrics, pose_errors, rgb_metrics, valid_depth_mask
from voxeltto.pipeline import render_views
from voxeltto.render import RENDER_MODES, RenderMode
from voxeltto.tto.config import PAPER_CHOICES

__all__ = [
    "PROTOCOLS",
    "EvalProtocol",
    "PAPER_PROCESS_RES",
    "WITHOUT_TTO",
    "CAMERA_ENC",
    "paper_overrides",
    "paper_mismatches",
    "FrameSelection",
    "FrameSplit",
    "FRAME_SELECTION",
    "DEPTH_UNITS",
    "Setting",
    "ProtocolConfig",
    "SceneReconstruction",
    "select_frames",
    "frame_selection_for",
    "parse_settings",
    "reconstruct_setting",
    "protocol_metrics",
    "evaluate_scene",
    "DTU_CONTEXT_IDS",
    "DTU_TEST_IDS",
]

# The evaluation protocols: ``default`` (ours) and ``paper`` (the paper's alignment, "w/o TTO" rows,
# 518 px and the paper's TTO route); see the module docstring and docs/evaluation.md.
EvalProtocol = Literal["default", "paper"]
PROTOCOLS: tuple[str, ...] = typing.get_args(EvalProtocol)
# The paper states its runtime at 518^2 (§ Runtime: "For ten 518x518 images"); DA3's own default is 504.
PAPER_PROCESS_RES = 518
# The name of the no-TTO setting under ``paper``: the frozen VFM's prediction (no LoRA step, no
# TTO alignment of the scene), as the paper's "w/o TTO" rows.
WITHOUT_TTO = "w/o TTO"


def paper_overrides() -> list[str]:
    """:data:`voxeltto.tto.config.PAPER_CHOICES` as dotted model overrides (``tto.<field>=<value>``)."""

    def text(v: object) -> str:
        return ("true" if v else "false") if isinstance(v, bool) else str(v)

    return [f"tto.{k}={text(v)}" for k, v in PAPER_CHOICES.items()]


def paper_mismatches(tto_cfg) -> dict[str, tuple[object, object]]:
    """{field: (value, paper's value)} where a TTOConfig differs from PAPER_CHOICES."""

    return {k: (getattr(tto_cfg, k), v) for k, v in PAPER_CHOICES.items() if getattr(tto_cfg, k) != v}


# The sparse-view DTU split of pixelNeRF / RegNeRF (Niemeyer et al. 2022): context views are
# taken in this order, test views are these 25 frames.
DTU_CONTEXT_IDS = (25, 22, 28, 40, 44, 48, 0, 8, 13)
DTU_TEST_IDS = (
    1,
    2,
    9,
    10,
    11,
    12,
    14,
    15,
    23,
    24,
    26,
    27,
    29,
    30,
    31,
    32,
    33,
    34,
    35,
    41,
    42,
    43,
    45,
    46,
    47,
)


@dataclass
class FrameSelection(Config):
    """How one scene's frames are split into context and test views.

    strategy ``window`` (video sequences): a window of ``window`` + 1 consecutive frames starts at
    a seeded random offset; ``n_context`` context frames are evenly spaced over it (first and
    last included) and ``n_test`` test frames are drawn (seeded) from the frames strictly inside
    the window that are not context frames, so test views are interpolated, never extrapolated.
    strategy ``fixed``: ``context_ids[:n_context]`` and ``test_ids[:n_test]`` (``n_test`` <= 0:
    all of them), e.g. the DTU split; ids past the scene's frame count are an error.
    """

    strategy: str = "window"
    """"window" (video sequences: a seeded window of consecutive frames) or "fixed" (the listed ids)."""
    n_context: int = 8
    """Context views (the model's input); >= 1."""
    n_test: int = 4
    """Test views: "window" draws up to this many (<= 0: none); "fixed" takes ``test_ids[:n_test]`` (<= 0:
    all of them)."""
    window: int = 60
    """"window" only: frames from the first to the last context frame (clipped to the scene's length - 1)."""
    context_ids: list[int] = field(default_factory=list)
    """"fixed" only: frame ids of the context views, in order of use (the first ``n_context`` are taken)."""
    test_ids: list[int] = field(default_factory=list)
    """"fixed" only: frame ids of the test views (the first ``n_test`` are taken)."""

    def __post_init__(self) -> None:
        if self.strategy not in ("window", "fixed"):
            raise ConfigError(f"frame selection strategy must be 'window' or 'fixed', got {self.strategy!r}")
        if self.n_context < 1:
            raise ConfigError(f"frame selection needs n_context >= 1, got {self.n_context}")
        if self.strategy == "window" and self.window < 1:
            raise ConfigError(f"frame selection window must be >= 1 frames, got {self.window}")


# Per dataset (the window is the dataset's training frame gap maximum, so the context overlaps as
# in training). Written down as a table in docs/evaluation.md; keep the two in step.
FRAME_SELECTION: dict[str, FrameSelection] = {
    "replica": FrameSelection("window", 8, 4, 80),
    "scannetpp": FrameSelection("window", 8, 4, 24),
    "arkitscenes": FrameSelection("window", 8, 4, 60),
    "infinigen": FrameSelection("window", 8, 4, 40),
    "dl3dv": FrameSelection("window", 8, 4, 48),
    "tanks_temples": FrameSelection("window", 8, 4, 24),
    "dtu": FrameSelection("fixed", 3, 0, context_ids=list(DTU_CONTEXT_IDS), test_ids=list(DTU_TEST_IDS)),
}

# (rmse_factor, unit) of each dataset's depth: metres -> cm for the metric RGB-D datasets.
DEPTH_UNITS: dict[str, tuple[float, str]] = {
    "replica": (100.0, "cm"),
    "scannetpp": (100.0, "cm"),
    "arkitscenes": (100.0, "cm"),
    "infinigen": (100.0, "cm"),
    "dtu": (1.0, "mm"),
}


def frame_selection_for(dataset: str, **overrides: Any) -> FrameSelection:
    """The dataset's :data:`FRAME_SELECTION` (``window`` default for unknown ones) with
    ``overrides`` (n_context, n_test, window; None values are ignored)."""
    base = FRAME_SELECTION.get(dataset, FrameSelection())
    kw = {k: v for k, v in overrides.items() if v is not None}
    unknown = set(kw) - {"strategy", "n_context", "n_test", "window", "context_ids", "test_ids"}
    if unknown:
        raise ConfigError(f"unknown frame selection fields {sorted(unknown)}")
    return base.replace(**kw) if kw else base.replace()


@dataclass
class FrameSplit:
    """Indices into a scene's frame list: context (model input) and test (held out), sorted."""

    context: list[int]
    test: list[int]


def _scene_seed(dataset: str, scene: str, seed: int) -> int:
    # crc32, not hash(): Python salts str hashes per process
    return zlib.crc32(f"{dataset}/{scene}/{int(seed)}".encode())


def select_frames(
    num_frames: int, sel: FrameSelection, *, dataset: str = "", scene: str = "", seed: int = 0
) -> FrameSplit:
    """Context/test frame indices of a scene with ``num_frames`` frames (see :class:`FrameSelection`).

    Deterministic in (dataset, scene, seed). Raises ``ValueError`` when the scene has fewer
    frames than context views.
    """
    if num_frames < sel.n_context:
        raise InputError(
            f"{dataset}/{scene}: {num_frames} frames, fewer than the {sel.n_context} context views asked for"
        )
    if sel.strategy == "fixed":
        ctx = [int(i) for i in sel.context_ids[: sel.n_context]]
        tst = [int(i) for i in (sel.test_ids if sel.n_test <= 0 else sel.test_ids[: sel.n_test])]
        if len(ctx) < sel.n_context:
            raise ConfigError(f"fixed frame selection lists {len(ctx)} context ids, {sel.n_context} "
                              "asked for")
        bad = [i for i in ctx + tst if not 0 <= i < num_frames]
        if bad:
            raise InputError(
                f"{dataset}/{scene}: fixed frame ids {bad[:5]} out of range for {num_frames} frames"
            )
        if set(ctx) & set(tst):
            both = sorted(set(ctx) & set(tst))
            raise ConfigError(f"fixed frame selection: ids {both} are context and test")
        return FrameSplit(sorted(ctx), sorted(tst))
    rng = np.random.default_rng(_scene_seed(dataset, scene, seed))
    span = min(sel.window, num_frames - 1)
    start = int(rng.integers(0, num_frames - span)) if num_frames - span > 0 else 0
    if sel.n_context == 1:
        ctx = [start]
    else:
        ctx = sorted({int(round(x)) for x in np.linspace(start, start + span, sel.n_context)})
    inside = [i for i in range(ctx[0] + 1, ctx[-1]) if i not in set(ctx)]
    k = min(max(sel.n_test, 0), len(inside))
    tst = sorted(int(i) for i in rng.choice(inside, size=k, replace=False)) if k else []
    return FrameSplit(ctx, tst)


CAMERA_ENC = "Camera Enc."  # the paper's name of the camera-encoder row (DTU table)


@dataclass
class Setting:
    """How a scene is reconstructed: ``tto_steps`` None = no TTO (feed-forward, Umeyama-aligned),
    an int = TTO for that many steps against the context cameras (0 = alignment only);
    ``camera_enc``: no TTO, the VFM conditioned on the context cameras through its camera encoder
    and the head lifting with them (``Backend.predict_posed``; the paper's "Camera Enc." row);
    ``refine_steps``: after TTO, that many steps of :func:`voxeltto.refine.refine` of the scene
    against the context views (``refine@N``; the ablation's "+ refine" row)."""

    name: str
    tto_steps: int | None = None
    camera_enc: bool = False
    refine_steps: int | None = None

    @property
    def uses_tto(self) -> bool:
        return self.tto_steps is not None


def _steps(name: str, prefix: str, least: int, what: str) -> int:
    """N of a ``prefix@N`` setting (:class:`ConfigError` unless an integer >= ``least``)."""
    try:
        k = int(name[len(prefix) + 1:])
    except ValueError:
        raise ConfigError(f"setting {name!r}: expected {prefix}@<steps>") from None
    if k < least:
        raise ConfigError(f"setting {name!r}: {what} must be >= {least}")
    return k


def parse_settings(spec: str | list[str], tto_steps: int = 20, protocol: str = "default") -> list[Setting]:
    """``"no-tto,tto"`` -> settings; ``tto`` uses ``tto_steps``, ``tto@N`` N steps, ``camera-enc``
    the camera-encoder route, ``refine@N`` TTO (``tto_steps``) then N refinement steps. Under the
    ``paper`` protocol ``no-tto`` is named :data:`WITHOUT_TTO` ("w/o TTO"), the frozen VFM's
    prediction (``tto_steps`` None), and ``camera-enc`` :data:`CAMERA_ENC` ("Camera Enc.")."""
    if protocol not in PROTOCOLS:
        raise ConfigError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}", param="protocol")
    names = spec.split(",") if isinstance(spec, str) else list(spec)
    out: list[Setting] = []
    for raw in names:
        n = raw.strip()
        if not n:
            continue
        if n in ("no-tto", WITHOUT_TTO):
            out.append(Setting(WITHOUT_TTO if protocol == "paper" else "no-tto", None))
        elif n in ("camera-enc", CAMERA_ENC):
            out.append(Setting(CAMERA_ENC if protocol == "paper" else "camera-enc", None, camera_enc=True))
        elif n == "tto":
            out.append(Setting(f"tto@{int(tto_steps)}", int(tto_steps)))
        elif n.startswith("tto@"):
            out.append(Setting(n, _steps(n, "tto", 0, "TTO steps")))
        elif n.startswith("refine@"):
            out.append(Setting(n, int(tto_steps), refine_steps=_steps(n, "refine", 1, "refinement steps")))
        else:
            raise ConfigError(f"unknown setting {n!r}; use no-tto, camera-enc, tto, tto@<steps> or "
                              "refine@<steps>")
    if not out:
        raise ConfigError("no evaluation settings given (use e.g. no-tto,tto)")
    if len({s.name for s in out}) != len(out):
        raise ConfigError(f"duplicate settings in {spec!r}")
    return out


@dataclass
class ProtocolConfig(Config):
    """renderer: V or R at evaluation; depth_scale: the no-TTO depth scale policy (``umeyama``: the
    pose alignment's scale, whichever alignment that is, or ``median``; after TTO it is always
    ``none``); no_tto_align: the no-TTO pose alignment (``umeyama``, or ``first_camera`` as the
    TTO rows and the paper); min/max_depth: the valid ground-truth range."""

    renderer: RenderMode = "V"
    """Evaluation renderer: "V" (stochastic-solid volume rendering) or "R" (3DGS rasterization)."""
    depth_scale: Literal["umeyama", "median"] = "umeyama"
    """No-TTO rendered depth into ground-truth units: "umeyama" (the pose alignment's scale, whichever
    ``no_tto_align`` picks) or "median" (per-protocol median scaling); after TTO no scale is applied."""
    no_tto_align: Literal["umeyama", "umeyama_axes", "first_camera"] = "umeyama"
    """No-TTO alignment of the predicted to the given context cameras (``metrics.pose_errors``):
    "umeyama" (Sim(3) of the camera centres, the camera axes added when the centres are degenerate),
    "umeyama_axes" (pose-aware: centres and camera axes, always) or "first_camera" (as the TTO
    rows); first camera below 3 views."""
    min_depth: float = 0.0
    """Ground-truth depth counts as valid only above this (ground-truth units)."""
    max_depth: float | None = None
    """Ground-truth depth counts as valid only below this (ground-truth units; None: no upper bound)."""
    rmse_factor: float = 1.0
    """Factor on the reported depth RMSE (100: metres -> cm); the other depth metrics are unit-free."""
    depth_unit: str = "gt units"
    """Name of the reported RMSE's unit after ``rmse_factor`` (e.g. "cm"); a label only."""

    def __post_init__(self) -> None:
        if self.renderer not in RENDER_MODES:
            raise ConfigError(f"renderer must be one of {RENDER_MODES}, got {self.renderer!r}")
        if self.depth_scale not in ("umeyama", "median"):
            raise ConfigError(f"depth_scale must be 'umeyama' or 'median', got {self.depth_scale!r}")
        self.check_choices()


@dataclass
class SceneReconstruction:
    """A setting's scene: Gaussians in its frame, ``to_frame`` mapping the given (ground-truth)
    world into that frame, pose errors of the context cameras and stage times."""

    gaussians: Any
    to_frame: Sim3
    pose: dict
    depth_scale: str
    gt_scale: float  # multiplies rendered depth into ground-truth units
    timings_s: dict[str, float]
    tto_losses: list[float] | None = None


def _sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def reconstruct_setting(
    backend, context: Views, setting: Setting, *, progress: bool = False, depth_scale: str = "umeyama",
    align: str = "umeyama",
) -> SceneReconstruction:
    """Reconstruct ``context`` under ``setting`` (see the module docstring). ``align``: the no-TTO
    alignment (``umeyama``; ``first_camera`` as the TTO rows, the ``paper`` protocol)."""
    t0 = time.perf_counter()
    if setting.camera_enc:
        pred = backend.predict_posed(context.images.to(backend.device), context.cameras.to(backend.device))
        _sync()
        rec = SceneReconstruction(pred.gaussians, Sim3.identity(torch.float64),
                                  _own_pose_errors(pred, context), "none", 1.0,
                                  {"reconstruct": time.perf_counter() - t0})
    elif setting.uses_tto:
        pred, rec = _with_tto(backend, context, setting, progress, t0)
    else:
        pred, rec = _without_tto(backend, context, depth_scale, align, t0)
    rec.timings_s.update({k: float(v) for k, v in (pred.timings_s or {}).items()})
    return rec


def _own_pose_errors(pred, context: Views) -> dict:
    """The pose errors of the cameras the model itself predicted, each set in its first camera's frame."""

    cams = pred.pose_cameras if pred.pose_cameras is not None else pred.cameras
    return pose_errors(cams.to("cpu", torch.float64), context.cameras.to(dtype=torch.float64),
                       align="first_camera")


def _with_tto(backend, context: Views, setting: Setting, progress: bool, t0: float):
    """TTO against the context cameras (then ``setting.refine_steps`` of refinement): the scene in
    their frame."""
    if len(context) < 2:
        raise InputError("the TTO setting needs >= 2 context views with cameras")
    device = backend.device
    images = context.images.to(device)
    pred, losses = backend.optimize(images, context.cameras.to(device), int(setting.tto_steps),
                                    progress=progress)
    _sync()
    pose = _own_pose_errors(pred, context)
    gaussians = pred.gaussians
    if setting.refine_steps:
        from voxeltto.refine import RefineConfig, refine

        t1 = time.perf_counter()
        res = refine(gaussians.detach(), images, context.cameras.to(device),
                     RefineConfig(steps=int(setting.refine_steps)), posed=True, progress=progress)
        gaussians = res.gaussians.to(device)
        pred.timings_s = {**(pred.timings_s or {}), "refine": time.perf_counter() - t1}
    return pred, SceneReconstruction(gaussians, Sim3.identity(torch.float64), pose, "none", 1.0,
                                     {"reconstruct": time.perf_counter() - t0}, [float(x) for x in losses])


def _without_tto(backend, context: Views, depth_scale: str, align: str, t0: float):
    """The model alone, its frame aligned to the context cameras by ``align`` (first camera with
    fewer than 3 views)."""

    pred = backend.predict(context.images.to(backend.device))
    _sync()
    gt = context.cameras.to(dtype=torch.float64)
    align = align if align == "first_camera" or len(context) >= 3 else "first_camera"
    cams = pred.cameras.to("cpu", torch.float64)  # the frame the Gaussians are in
    _, pred_to_gt = align_poses(cams, gt, align)
    policy = depth_scale if depth_scale == "median" else (
        "first_camera" if align == "first_camera" else "umeyama")
    return pred, SceneReconstruction(pred.gaussians, pred_to_gt.inverse(), pose_errors(cams, gt, align=align),
                                     policy, float(pred_to_gt.s), {"reconstruct": time.perf_counter() - t0})


def _frame_cameras(cams: Cameras, to_frame: Sim3) -> Cameras:
    w2c = to_frame.apply_w2c(cams.w2c.double())
    return Cameras(w2c.float(), cams.K.float(), cams.height, cams.width)


def _depth_into(out: dict, per_view: dict, rdepth: Tensor, views: Views, depth_scale: str | float,
                cfg: ProtocolConfig) -> None:
    """The depth metrics and coverage against ``views.depths`` into ``out`` (means) and ``per_view``
    (nothing when no ground-truth pixel is valid)."""

    gd = views.depths.float().cpu()
    valid = valid_depth_mask(gd, views.masks, min_depth=cfg.min_depth, max_depth=cfg.max_depth)
    if not bool(valid.any()):
        return
    d = depth_metrics(rdepth.float().cpu(), gd, views.masks, scale=depth_scale, min_depth=cfg.min_depth,
                      max_depth=cfg.max_depth, rmse_factor=cfg.rmse_factor, per_view=True)
    cov = [float(((rdepth[i] > 0) & valid[i]).sum() / valid[i].sum()) if bool(valid[i].any())
           else float("nan") for i in range(len(views))]
    for k in ("rmse", "abs_rel", "delta_1.05", "delta_1.10", "delta_1.25"):
        out[k] = d[k]
        per_view[k] = d["per_view"][k]
    finite_cov = [c for c in cov if c == c]
    out["coverage"] = sum(finite_cov) / len(finite_cov)
    per_view["coverage"] = cov
    out["depth_scale_factor"] = d["scale"]


def protocol_metrics(
    renders: Tensor,
    rdepth: Tensor,
    views: Views,
    *,
    lpips_net=None,
    depth_scale: str | float = "none",
    cfg: ProtocolConfig | None = None,
) -> dict:
    """Metrics of renders (N, 3, H, W) / rendered depth (N, H, W) (0 = empty) against ``views``.

    Returns per-view lists under ``per_view`` and means at the top: psnr, ssim, lpips (None when
    no LPIPS network), and with ground-truth depth rmse, abs_rel, delta_*, coverage, depth_scale.
    """

    cfg = cfg or ProtocolConfig()
    gt = views.images.float().cpu()
    rgb = rgb_metrics(renders.float().cpu(), gt)
    if lpips_net is not None:
        # on the network's device (the renders come back on the CPU)
        dev = next(iter(lpips_net.parameters())).device
        with torch.no_grad():
            lp = lpips_net(renders.float().clamp(0, 1).to(dev), gt.to(dev)).cpu().tolist()
        rgb["lpips"] = lp
        rgb["mean"]["lpips"] = sum(lp) / len(lp)
    out: dict[str, Any] = {
        "views": len(views),
        "psnr": rgb["mean"]["psnr"],
        "ssim": rgb["mean"]["ssim"],
        "lpips": rgb["mean"].get("lpips"),
    }
    per_view: dict[str, list] = {
        "name": list(views.names),
        "psnr": rgb["psnr"],
        "ssim": rgb["ssim"],
        "lpips": rgb.get("lpips", [None] * len(views)),
    }
    if views.depths is not None:
        _depth_into(out, per_view, rdepth, views, depth_scale, cfg)
    out["per_view"] = per_view
    return out


def evaluate_scene(
    backend,
    context: Views,
    test: Views | None,
    setting: Setting,
    cfg: ProtocolConfig,
    *,
    lpips_net=None,
    progress: bool = False,
    surface=None,
) -> dict:
    """One scene under one setting: {"input": metrics, "test": metrics or None, "pose": errors,
    "depth_scale": policy, "timings_s": {...}, "counts": {...}}.

    ``surface``: optional callable (depth (N, H, W) in ground-truth units, alpha (N, H, W), views)
    -> dict, e.g. :class:`voxeltto.eval.surface.DTUSurface`; its result goes under each protocol's
    ``surface`` and its ``chamfer_*`` values next to the image metrics."""

    rec = reconstruct_setting(backend, context, setting, progress=progress, depth_scale=cfg.depth_scale,
                              align=cfg.no_tto_align)
    # rendered on the backend's device (render_views returns CPU tensors)
    g = rec.gaussians.detach().to(dtype=torch.float32)
    res: dict[str, Any] = {
        "setting": setting.name,
        "tto_steps": setting.tto_steps,
        "pose": rec.pose,
        "depth_scale": rec.depth_scale,
        "counts": {"gaussians": len(g)},
        "timings_s": dict(rec.timings_s),
    }
    if rec.tto_losses is not None:
        res["tto_loss"] = rec.tto_losses
    for proto, views in (("input", context), ("test", test)):
        if views is None or len(views) == 0:
            res[proto] = None
            continue
        t0 = time.perf_counter()
        renders, rdepth, ralpha = render_views(
            g, _frame_cameras(views.cameras.to("cpu"), rec.to_frame).to(g.means.device), cfg.renderer
        )
        res["timings_s"][f"render_{proto}"] = time.perf_counter() - t0
        # rendered depth is in the setting's frame: into ground-truth units first
        rdepth = rdepth * rec.gt_scale
        scale = "median" if rec.depth_scale == "median" else "none"
        res[proto] = protocol_metrics(renders, rdepth, views, lpips_net=lpips_net, depth_scale=scale, cfg=cfg)
        if "depth_scale_factor" in res[proto]:  # the whole factor from rendered to ground-truth depth
            res[proto]["depth_scale_factor"] *= rec.gt_scale
        if surface is not None:  # the rendered depth at the given cameras, in their units
            t0 = time.perf_counter()
            surf = surface(rdepth, ralpha, views)
            res["timings_s"][f"surface_{proto}"] = time.perf_counter() - t0
            res[proto]["surface"] = surf
            res[proto].update({k: v for k, v in surf.items() if k.startswith("chamfer_")})
        res[proto]["renders"] = renders  # dropped before writing JSON; kept for figures
    return res
