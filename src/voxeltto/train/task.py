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

import warnings
from pathlib import Path

from torch import nn

from voxeltto.data.views import Views

from .config import ConfigError, LossConfig, ModelSpec
from .losses import TrainPrediction

__all__ = ["VoxelTTOTask"]


class VoxelTTOTask(nn.Module):
    find_unused_parameters = True  # a clip may leave parts of the sparse U-Net unused

    def __init__(self, model: nn.Module, render_mode: str = "V", *, near: float = 0.01,
                 vfm_input: str = "cameras"):
        super().__init__()
        if render_mode not in ("V", "R"):
            raise ConfigError(f"loss.render_mode must be 'V' or 'R', got {render_mode!r}")
        if vfm_input not in ("cameras", "unposed"):
            raise ConfigError(f"model.vfm_input must be 'cameras' or 'unposed', got {vfm_input!r}")
        self.model = model
        self.render_mode = render_mode
        self.near = near
        self.vfm_input = vfm_input

    @property
    def trainable(self) -> nn.Module:
        return self.model.head

    @classmethod
    def from_spec(cls, spec: ModelSpec, loss: LossConfig) -> VoxelTTOTask:
        from voxeltto.model import VoxelTTO, VoxelTTOConfig

        try:
            mcfg = VoxelTTOConfig.preset(spec.preset)
            if spec.overrides:
                mcfg = mcfg.override(list(spec.overrides))
        except ValueError as e:
            raise ConfigError(f"model.preset/overrides: {e}") from None
        model = VoxelTTO(mcfg)
        if spec.vfm_weights:
            from voxeltto.vfm.checkpoint import load_state_dict_file

            p = Path(spec.vfm_weights)
            if not p.is_file():
                raise ConfigError(f"model.vfm_weights: no safetensors file at {p}")
            # not strict: official DA3-GIANT files also hold its GS head, which VoxelTTO does not build
            rep = load_state_dict_file(model.vfm, p, strict=False)
            if rep.missing or rep.mismatched:
                raise ConfigError(f"model.vfm_weights {p} does not fit VFM preset {spec.preset!r}: {rep}")
            if rep.unexpected:
                warnings.warn(f"model.vfm_weights {p}: ignoring {len(rep.unexpected)} key(s) the model does "
                              f"not use, e.g. {rep.unexpected[:3]}", stacklevel=2)
            model.vfm.requires_grad_(False)
        return cls(model, loss.render_mode, vfm_input=spec.vfm_input)

    def set_grad_checkpointing(self, on: bool) -> None:
        """Recompute the head's activations in backward (the renderer checkpoints its own chunks)."""
        head = self.model.head
        if hasattr(head, "set_grad_checkpointing"):
            head.set_grad_checkpointing(on)
            return
        self._ckpt = bool(on)

    def _head_forward(self, views: Views):
        return self.model(views.images, views.cameras, vfm_input=self.vfm_input)

    def forward(self, views: Views) -> TrainPrediction:
        from voxeltto.render import render

        if getattr(self, "_ckpt", False) and self.training:
            from torch.utils.checkpoint import checkpoint

            out = checkpoint(self._head_forward, views, use_reentrant=False)
        else:
            out = self._head_forward(views)
        r = render(out.gaussians, out.cameras, mode=self.render_mode, near=self.near)
        s = out.normalization.s.to(r.depth)  # user -> head frame scale; camera z scales by it
        if self.render_mode == "V":
            depth, valid = r.depth, r.valid
        else:
            depth, valid = r.depth_expected_norm, r.alpha > 0.5
        return TrainPrediction(rgb=r.rgb, depth=depth / s, depth_valid=valid, alpha=r.alpha,
                               vfm_depth=(out.depth / s.to(out.depth)).detach())
