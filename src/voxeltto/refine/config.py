"""Refinement settings: one typed config, every choice of the recipe a field."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from voxeltto.core.config import Config
from voxeltto.core.errors import ConfigError

__all__ = ["RefineConfig"]


@dataclass
class RefineConfig(Config):
    """Per-scene optimisation of the Gaussians against their input views (:func:`voxeltto.refine.refine`).

    The recipe is 3D Gaussian Splatting's (Kerbl et al. 2023): one view per step in a shuffled
    order, loss ``(1 - ssim_weight) L1 + ssim_weight (1 - SSIM)``, Adam with one learning rate per
    parameter group, the means' rate scaled by the scene extent and decayed exponentially, SH bands
    switched on one at a time, densification by the screen-space gradient and pruning of the
    transparent. The defaults are 3DGS's, except where a few hundred steps are not 30 000 (the
    schedule fields below say so).
    """

    steps: int = 300
    """Optimisation steps (one input view each)."""
    render_mode: Literal["V", "R"] = "V"
    """Renderer: V (stochastic solid, median depth) or R (3DGS rasterization)."""
    ssim_weight: float = 0.2
    """Weight of 1 - SSIM in the photometric loss (3DGS's lambda_dssim)."""
    depth_weight: float = 0.0
    """Weight of the depth term: mean |d - d0| / d0 over the pixels where both are valid, d0 the start
    scene's own rendered depth at the input cameras (its median depth under V). 0: off."""
    lr_means: float = 1.6e-4
    """Means' learning rate at step 0, times the scene extent (3DGS: 1.6e-4)."""
    lr_means_final: float = 1.6e-6
    """Means' rate at the last step (exponential decay from ``lr_means``; 3DGS: 1.6e-6 at 30 k steps)."""
    lr_scales: float = 5e-3
    """Rate of the log scales."""
    lr_quats: float = 1e-3
    """Rate of the (unnormalised) quaternions."""
    lr_opacities: float = 5e-2
    """Rate of the opacity logits."""
    lr_sh0: float = 2.5e-3
    """Rate of the SH DC band."""
    lr_shN: float = 2.5e-3 / 20
    """Rate of the higher SH bands (3DGS: the DC rate / 20)."""
    sh_interval: int = 100
    """Steps between switching on one more SH band (3DGS: 1000 of 30 000). A start that carries
    higher bands already (a feed-forward scene) begins at its highest non-zero band."""
    densify: bool = True
    """Clone and split by the screen-space gradient (:mod:`voxeltto.refine.strategy`)."""
    densify_start: int = 50
    """First step that densifies (3DGS: 500)."""
    densify_stop_frac: float = 0.5
    """Densification stops after this fraction of ``steps`` (3DGS: 15 000 of 30 000)."""
    densify_every: int = 50
    """Steps between densifications (3DGS: 100)."""
    grad_threshold: float = 2e-4
    """Mean screen-space gradient norm (NDC units, as 3DGS) above which a Gaussian grows."""
    dense_frac: float = 0.01
    """Gaussians whose largest scale is below this fraction of the extent are cloned, the others split."""
    max_gaussians: int = 2_000_000
    """Densification adds nothing beyond this count."""
    prune_opacity: float = 0.005
    """Gaussians below this opacity are removed at each densification step and at the end."""
    recolor: bool = False
    """Before the first step, set each Gaussian's colour to the mean of the input pixels its centre
    lands on where it is not occluded, higher SH bands zeroed
    (:func:`voxeltto.refine.init.recolor_from_views`)."""
    filter3d: bool = True
    """Render through Mip-Splatting's 3D filter at the input views' sampling and fold it into the
    result (:mod:`voxeltto.render.filter3d`): no Gaussian narrower than the finest pixel that saw it."""
    pose_opt: bool | None = None
    """Per-view se(3) correction and focal factor; None: on for unposed scenes, off when cameras were
    given (the given cameras stay fixed)."""
    lr_pose: float = 1e-2
    """Adam rate of the pose corrections (rotation vector in radians, translation in scene units
    divided by the extent)."""
    lr_focal: float = 1e-2
    """Adam rate of the per-view log focal factor."""
    pose_decay: float = 0.01
    """The pose and focal rates decay exponentially to this fraction of themselves over the run."""
    eval_every: int = 50
    """Steps between measurements of the curve (input and held-out PSNR)."""
    seed: int = 0
    """Seed of the view order and of the split samples."""

    def validate(self) -> RefineConfig:
        """``self`` when every field is valid, else :class:`ConfigError` naming the field."""
        type(self).from_dict(self.to_dict())
        for name in ("steps", "sh_interval", "densify_start", "densify_every", "eval_every", "max_gaussians"):
            v = getattr(self, name)
            low = 0 if name == "steps" else 1
            if v < low:
                raise ConfigError(f"refine.{name} must be >= {low}, got {v}", param=name)
        for name in ("ssim_weight", "densify_stop_frac"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"refine.{name} must be in [0, 1], got {v}", param=name)
        for name in ("depth_weight", "lr_means", "lr_means_final", "lr_scales", "lr_quats", "lr_opacities",
                     "lr_sh0", "lr_shN", "grad_threshold", "dense_frac", "prune_opacity", "lr_pose",
                     "lr_focal", "pose_decay"):
            v = getattr(self, name)
            if not v >= 0.0:
                raise ConfigError(f"refine.{name} must be >= 0, got {v}", param=name)
        if self.lr_means_final > self.lr_means:
            raise ConfigError(f"refine.lr_means_final ({self.lr_means_final}) must not exceed lr_means "
                              f"({self.lr_means})", param="lr_means_final")
        return self
