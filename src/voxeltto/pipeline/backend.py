"""What a backend is (:class:`Backend`, :class:`Prediction`) and the real one: a
:class:`~voxeltto.model.VoxelTTO` (built by :func:`voxeltto.build.build_model`) with TTO
(:mod:`voxeltto.tto`) for the posed route."""

from __future__ import annotations

import sys
import warnings
from dataclasses import dataclass, field, replace
from typing import Literal, Protocol, get_args, runtime_checkable

import torch
from torch import Tensor

from voxeltto.build import DEFAULT_PRESET, build_model, bundled_weights
from voxeltto.core import Cameras, Gaussians
from voxeltto.core.errors import VoxelTTOWarning
from voxeltto.head.normalize import gaussians_to_user
from voxeltto.head.out_of_core import SceneOnDisk
from voxeltto.tto import PAPER_CHOICES, TTOConfig, run_tto
from voxeltto.vfm.lora import disable_lora

__all__ = ["ROUTES", "Backend", "Prediction", "Route", "VoxelTTOBackend", "load_backend"]

# The posed route: "default" (this project's TTO settings per preset: given-camera lift, scale fit,
# ...), "paper" (every TTO choice the paper's; docs/paper_fidelity.md) or "camera_enc" (no TTO: the
# VFM conditioned on the given cameras through DA3's camera encoder, the head lifting with them; the
# paper's "Camera Enc." comparison row)
Route = Literal["default", "paper", "camera_enc"]
ROUTES: tuple[str, ...] = get_args(Route)


@dataclass
class Prediction:
    """What a backend predicts for N views of size H x W.

    gaussians: the scene; cameras: (N) predicted cameras in the same frame as ``gaussians``;
    depth: (N, H, W) camera z; conf: (N, H, W) depth confidence (DA3: >= 1); voxels: occupied
    voxel count; timings_s: optional finer per-stage times (added to the run's); pose_cameras:
    the cameras the model itself predicts, compared with given cameras for the pose errors (with
    given cameras the outputs use those, so ``cameras`` would show no error).
    """

    gaussians: Gaussians | None  # None while the scene is on disk (``scene``)
    cameras: Cameras
    depth: Tensor  # or a ViewStack (out-of-core windows)
    conf: Tensor
    voxels: int
    timings_s: dict[str, float] = field(default_factory=dict)
    pose_cameras: Cameras | None = None  # the cameras the model predicts (pose errors); None: cameras
    tto_log: list[dict] | None = None  # per TTO step: loss, rot_err_deg, trans_err (the TTO's own log)
    scale_fit: dict | None = None  # the depth-scale fit to the given cameras (voxeltto.tto.scale)
    depth_refine: dict | None = None  # the photometric depth refinement's report (voxeltto.tto.refine)
    free_space: dict | None = None  # the free-space filter's report (voxeltto.tto.refine)
    tto_choices: dict | None = None  # the route-defining TTO settings that ran (PAPER_CHOICES' fields)
    gaussian_conf: Tensor | None = None  # (G,) the confidence k_v of each Gaussian's voxel (export filters)
    scene: SceneOnDisk | None = None  # the Gaussians on disk (out-of-core windows; gaussians is None then)

    def loaded(self) -> Prediction:
        """This prediction with everything in memory: the Gaussians (and their voxel confidence)
        read from ``scene``, depth and conf from their view stacks. Itself when nothing is on disk."""
        if self.scene is None and isinstance(self.depth, Tensor) and isinstance(self.conf, Tensor):
            return self
        out = replace(self, depth=self.depth[:] if not isinstance(self.depth, Tensor) else self.depth,
                      conf=self.conf[:] if not isinstance(self.conf, Tensor) else self.conf)
        if self.scene is not None:
            out = replace(out, gaussians=self.scene.load(), gaussian_conf=self.scene.field("conf"),
                          scene=None)
        return out


@runtime_checkable
class Backend(Protocol):
    """The model as the pipeline uses it: every member :func:`reconstruct` and the evaluation call
    (:class:`voxeltto.pipeline.backend.VoxelTTOBackend` is the real one; the demo's geometry oracle
    and the tests' fakes are others).

    ``device``: where its inputs go. ``process_res`` / ``patch_size``: the longest image side the
    model runs at and its patch size (:func:`~voxeltto.pipeline.sizing.fit_size`); ``None`` for a
    backend that takes the views at their size.
    """

    name: str
    device: str
    process_res: int | None
    patch_size: int | None

    def predict(self, images: Tensor, *, masks: Tensor | None = None) -> Prediction:
        """Unposed: images (N, 3, H, W) in [0, 1] -> prediction in the model's frame. ``masks``
        (N, H, W) bool, in every method that takes it: the pixels to lift (None: all); a backend
        is called with it only when the user gave masks."""
        ...

    def optimize(self, images: Tensor, cameras: Cameras, steps: int, *, progress: bool = True,
                 depth_refine: bool | None = None, masks: Tensor | None = None
                 ) -> tuple[Prediction, list[float]]:
        """TTO against ``cameras`` for ``steps`` steps (0: alignment only). Returns the
        prediction in the cameras' frame and units, and the loss of every step.
        ``depth_refine`` overrides the preset's ``TTOConfig.depth_refine`` (None: keep it); the
        masked-out pixels neither vote in the depth-scale fits nor are lifted."""
        ...

    def predict_cameras(self, images: Tensor) -> Cameras:
        """The cameras the model predicts before TTO (pose errors "before"); may run the whole
        :meth:`predict`."""
        ...

    def predict_posed(self, images: Tensor, cameras: Cameras, *, masks: Tensor | None = None) -> Prediction:
        """The camera-encoder route (no TTO): the model conditioned on the given ``cameras``;
        the prediction in their frame and units, ``pose_cameras`` the model's own camera output."""
        ...


def say(progress: bool, msg: str) -> None:
    """One progress line on stderr (the pipeline's stage messages), when ``progress``."""
    if progress:
        print(msg, file=sys.stderr, flush=True)


def load_backend(preset: str | None, weights: str | None, device: str = "cpu", *,
                 overrides: list[str] | tuple[str, ...] = (), route: Route = "default") -> VoxelTTOBackend:
    """The VoxelTTO model for ``preset`` (default ``tiny``) with ``weights`` (a spec of
    :mod:`voxeltto.build`; None: the bundled ones), config ``overrides`` and the posed ``route``
    (``"paper"``: TTO with :data:`~voxeltto.tto.config.PAPER_CHOICES`). Parts the weights do not
    cover stay untrained (seeded) and a warning says so."""
    model, untrained = build_model(preset, weights, overrides=overrides, device=device)
    if weights == "random":
        warnings.warn("weights 'random': the model is untrained; outputs are meaningless", VoxelTTOWarning,
                      stacklevel=2)
    else:
        source = weights or bundled_weights(preset or DEFAULT_PRESET)
        for part in untrained:
            warnings.warn(f"{source} has no weights for the {part}; it stays untrained", VoxelTTOWarning,
                          stacklevel=2)
    return VoxelTTOBackend(model, device, route=route)


class VoxelTTOBackend:
    """:class:`Backend` of the real model (:class:`voxeltto.model.VoxelTTO`) and TTO."""

    name = "voxeltto"

    def __init__(self, model, device: str = "cpu", process_res: int | None = None, *,
                 route: Route = "default") -> None:
        self.model = model
        self.device = device
        # the TTO settings of the posed route: the preset's own, or the paper's choices over them
        # (voxeltto.tto.config.PAPER_CHOICES; the preset keeps what the paper does not state)
        self.route = route
        self.tto = model.cfg.tto.replace(**PAPER_CHOICES) if route == "paper" else model.cfg.tto
        # the longest image side the model runs at: the preset's (VoxelTTOConfig.process_res)
        self.process_res = int(process_res or model.cfg.process_res)
        self.patch_size = int(model.cfg.vfm.patch_size)

    def tto_config(self, steps: int, *, progress: bool = True, depth_refine: bool | None = None) -> TTOConfig:
        """The route's TTO settings for one run: ``steps`` steps, ``depth_refine`` overriding the
        route's choice unless None."""
        cfg = self.tto.replace(steps=int(steps), progress=progress)
        return cfg if depth_refine is None else cfg.replace(depth_refine=bool(depth_refine))

    def _prediction(self, out, pose_cams: Cameras | None = None) -> Prediction:
        s = float(out.normalization.s)
        return Prediction(out.gaussians_user().detach(), out.cameras_user(), (out.depth / s).detach(),
                          out.vfm.depth_conf[0].detach(), voxels=len(out.voxels),
                          pose_cameras=pose_cams if pose_cams is not None else out.vfm.cameras(0),
                          gaussian_conf=out.voxels.conf[out.voxel].detach())

    def predict(self, images: Tensor, *, masks: Tensor | None = None) -> Prediction:
        """The unposed prediction; ``masks`` (N, H, W) bool: the pixels to lift (None: all)."""
        with torch.no_grad():
            out = self.model(images.to(self.device), lift_mask=masks)
        return self._prediction(out)

    def predict_cameras(self, images: Tensor) -> Cameras:
        """The frozen VFM's cameras alone (the "before TTO" poses), without the head."""
        with torch.no_grad():
            out, _, _, _ = self.model.run_vfm(images.to(self.device))
        return out.cameras(0)

    def predict_posed(self, images: Tensor, cameras: Cameras, *, masks: Tensor | None = None) -> Prediction:
        """DA3's posed mode: the VFM conditioned on ``cameras`` (camera encoder; normalised as DA3
        normalises them), its depth lifted with those cameras (``VoxelTTO.forward(...,
        vfm_input="cameras")``, the camera-conditioned training's input); no TTO. Pose cameras: the
        VFM's own camera decoder output under that conditioning."""
        with torch.no_grad():
            out = self.model(images.to(self.device), cameras.to(self.device), vfm_input="cameras",
                             lift_mask=masks)
        return self._prediction(out)

    def optimize(self, images: Tensor, cameras: Cameras, steps: int, *, progress: bool = True,
                 depth_refine: bool | None = None, masks: Tensor | None = None
                 ) -> tuple[Prediction, list[float]]:
        """:func:`voxeltto.tto.run_tto` on the frozen VFM (0 steps: alignment only), then the voxel
        head on the adapted prediction; everything in the cameras' frame and units."""
        images = images.to(self.device)
        cfg = self.tto_config(steps, progress=progress, depth_refine=depth_refine)
        res = run_tto(self.model.vfm, images, cameras.to(self.device), cfg=cfg, mask=masks)
        cams_u, depth_u = res.lift_inputs()
        cams_h, depth_h = res.head_inputs()
        with torch.no_grad():
            feats = [p[0] for p, _ in res.output.feats]
            h = self.model.head(feats, images, depth_h, res.conf, cams_h)
        g = gaussians_to_user(h.decoded.gaussians, res.user_to_head).detach()
        if res.adapters is not None:
            disable_lora(self.model.vfm)  # this scene's adapters must not shape the next prediction
        pred = Prediction(g, cams_u, depth_u.detach(), res.conf.detach(), voxels=len(h.voxels),
                          pose_cameras=res.cameras_user, tto_log=list(res.history), scale_fit=res.scale_fit,
                          depth_refine=res.depth_refine, free_space=res.free_space,
                          tto_choices={k: getattr(cfg, k) for k in PAPER_CHOICES},
                          gaussian_conf=h.voxels.conf[h.decoded.voxel].detach())
        return pred, [float(r["loss"]) for r in res.history]
