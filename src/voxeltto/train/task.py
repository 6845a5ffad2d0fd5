"""The head-training task: frozen VFM + trainable head, rendered at the clip's own views.

``VoxelTTOTask(model, render_mode)(views) -> TrainPrediction``: the model is run with the clip's
cameras (so the head works in the TTO frame of those cameras, see :mod:`voxeltto.head.normalize`),
the Gaussians are rendered at the same cameras in that frame, and rendered depth and the VFM's
lifted depth are divided by the frame's scale so that they are in the clip's units, like its
ground-truth depth (camera z only changes by that scale between the two frames).

Only ``model.head`` (feature DPT, U-Net, decoder) is ``trainable``: it alone is optimized and
written to checkpoints; the VFM stays frozen and in eval mode.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from voxeltto.build import build_model
from voxeltto.core.cameras import Cameras
from voxeltto.core.errors import WeightsError
from voxeltto.data.views import Views
from voxeltto.render import RENDER_MODES, render

from .config import ConfigError, LossConfig, ModelSpec
from .losses import TrainPrediction

__all__ = ["VoxelTTOTask"]


class VoxelTTOTask(nn.Module):
    find_unused_parameters = True  # a clip may leave parts of the sparse U-Net unused

    def __init__(self, model: nn.Module, render_mode: str = "V", *, near: float = 0.01,
                 vfm_input: str = "cameras", target_views: int = 0, median_bisect: int = 0):
        super().__init__()
        if render_mode not in RENDER_MODES:
            raise ConfigError(f"loss.render_mode must be one of {RENDER_MODES}, got {render_mode!r}")
        if vfm_input not in ("cameras", "unposed"):
            raise ConfigError(f"model.vfm_input must be 'cameras' or 'unposed', got {vfm_input!r}")
        self.model = model
        self.render_mode = render_mode
        self.near = near
        self.vfm_input = vfm_input
        if target_views < 0:
            raise ConfigError(f"data.target_views must be >= 0, got {target_views}")
        self.target_views = int(target_views)
        if median_bisect < 0:
            raise ConfigError(f"loss.median_bisect must be >= 0, got {median_bisect}")
        self.median_bisect = int(median_bisect)

    @property
    def trainable(self) -> nn.Module:
        return self.model.head

    @classmethod
    def from_spec(cls, spec: ModelSpec, loss: LossConfig, target_views: int = 0) -> VoxelTTOTask:
        if spec.vfm_weights and not Path(spec.vfm_weights).is_file():
            raise ConfigError(f"model.vfm_weights: no safetensors file at {spec.vfm_weights}")
        try:
            # not strict on the VFM file: official DA3-GIANT files also hold its GS head, which
            # VoxelTTO does not build (build_model warns about the ignored keys)
            model, _ = build_model(spec.preset, "random", overrides=spec.overrides, seed=None,
                                   vfm_weights=spec.vfm_weights or None, vfm_strict=False)
        except (ValueError, WeightsError) as e:
            raise ConfigError(f"model.preset/overrides/vfm_weights: {e}") from None
        model.train()
        if spec.vfm_weights:
            model.vfm.requires_grad_(False)
        return cls(model, loss.render_mode, vfm_input=spec.vfm_input, target_views=target_views,
                   median_bisect=loss.median_bisect)

    def set_grad_checkpointing(self, on: bool) -> None:
        """Recompute the head's activations in backward (the renderer checkpoints its own chunks)."""
        head = self.model.head
        if hasattr(head, "set_grad_checkpointing"):
            head.set_grad_checkpointing(on)
            return
        self._ckpt = bool(on)

    def split(self, n: int) -> tuple[list[int], list[int]]:
        """(context, target) view indices of an n-view clip: ``target_views`` held out of the
        model's input, evenly spaced between the first and the last view (view 0 stays: it is the
        frame's reference), while >= 2 context views remain; else nothing is held out."""
        k = self.target_views
        if k <= 0 or n - k < 2:
            return list(range(n)), []
        # interior frames (interpolation, not extrapolation), evenly spaced
        tgt = sorted({1 + int((i + 0.5) * (n - 2) / k) for i in range(k)})
        return [i for i in range(n) if i not in tgt], tgt

    def _head_forward(self, views: Views):
        return self.model(views.images, views.cameras, vfm_input=self.vfm_input)

    def forward(self, views: Views) -> TrainPrediction:
        """Renders every view of the clip; with ``target_views`` the model sees only the context
        views, so the held-out ones supervise novel-view rendering (no VFM depth there: NaN)."""
        ctx, tgt = self.split(len(views))
        inputs = views.select(ctx) if tgt else views
        if getattr(self, "_ckpt", False) and self.training:
            from torch.utils.checkpoint import checkpoint

            out = checkpoint(self._head_forward, inputs, use_reentrant=False)
        else:
            out = self._head_forward(inputs)
        cams = out.cameras
        vfm_depth = out.depth
        if tgt:  # every view's camera in the head frame; the VFM saw only the context views
            w2c = out.normalization.apply_w2c(views.cameras.w2c.to(cams.w2c))
            cams = Cameras(w2c, views.cameras.K.to(cams.K), views.height, views.width)
            vfm_depth = torch.full((len(views), views.height, views.width), float("nan"),
                                   dtype=out.depth.dtype, device=out.depth.device)
            vfm_depth[ctx] = out.depth
        kw = {"median_newton": False, "median_iters": self.median_bisect} if self.median_bisect else {}
        r = render(out.gaussians, cams, mode=self.render_mode, near=self.near, **kw)
        s = out.normalization.s.to(r.depth)  # user -> head frame scale; camera z scales by it
        if self.render_mode == "V":
            depth, valid = r.depth, r.valid
        else:
            depth, valid = r.depth_expected_norm, r.alpha > 0.5
        return TrainPrediction(rgb=r.rgb, depth=depth / s, depth_valid=valid, alpha=r.alpha,
                               vfm_depth=(vfm_depth / s.to(vfm_depth)).detach())
