"""TTO settings (documented defaults)."""

from __future__ import annotations

from dataclasses import dataclass

from voxeltto.core.config import Config, register_preset

__all__ = ["TTOConfig"]


@dataclass
class TTOConfig(Config):
    """L_TTO = lambda_pose (L_rot + w_t L_trans) + lambda_K L_K (see :mod:`voxeltto.tto.losses`).

    After the loop the prediction is prepared for the voxel head: ``lift_cameras="given"``
    lifts the views that have a given camera with that camera (the user's poses are trusted;
    the adapted VFM supplies depth and the cameras of views without one), ``"predicted"`` with
    the adapted VFM's own aligned cameras. ``scale_fit`` then re-fits the depth scale to the
    lift cameras by cross-view consistency (:mod:`voxeltto.tto.scale`): the trajectory
    alignment's scale rests on the predicted translations, the least reliable output.
    ``depth_refine`` finally moves each pixel's depth within a narrow band to where its colour
    re-projects best into the other given views (:mod:`voxeltto.tto.refine`); it assumes
    brightness constancy, so it is on for the procedural ``tiny`` demo preset and off by default.
    ``free_space`` leaves out of the lift the given views' points that lie in front of a surface
    another given view sees (:func:`voxeltto.tto.refine.free_space_filter`): floaters.
    """

    steps: int = 20  # Adam steps on the adapters (the paper's budget)
    lr: float = 1e-3  # Adam learning rate of the adapters
    rank: int = 8  # LoRA rank
    alpha: float | None = None  # LoRA scale alpha / rank (None: 1)
    # LoRA down-projections A: "random" (kaiming-uniform) or "gradient" (the top-rank right-singular
    # vectors of the first step's loss gradient w.r.t. each adapted qkv weight; no extra pass)
    lora_init: str = "random"
    train_A: bool = True  # False: only the up-projections B are fitted (A stays at its init)
    blocks: list[int] | None = None  # adapted blocks (None: every block from alt_start)
    rot_loss: str = "angle"  # "angle" (geodesic, steady gradient near the optimum) or "chordal"
    lambda_pose: float = 1.0
    w_t: float = 1.0  # translation weight inside the pose term
    lambda_K: float = 0.1  # intrinsics term (0 disables it)
    beta_t: float = 0.1  # SmoothL1 transition of the (unit-mean-distance) translations
    beta_K: float = 0.01  # SmoothL1 transition of the image-size-normalised intrinsics
    schedule: str = "constant"  # "constant" or "cosine" (to 0.1 lr over the steps)
    keep_best: bool = True  # end on the adapters with the lowest loss seen (Adam at a high lr oscillates)
    early_stop_loss: float = 0.0  # stop once the loss is below this (0: never)
    early_stop_patience: int = 0  # stop after this many steps without a 1% improvement (0: never)
    ref_view_strategy: str = "first"  # predicted world = input view 0
    seed: int = 0  # LoRA A initialisation
    progress: bool = True  # tqdm bar with the per-step log
    lift_cameras: str = "given"  # "given" or "predicted" (see the class docstring)
    scale_fit: str = "rgb"  # "rgb", "depth", "rgb+depth" or "none": the consistency terms used
    scale_span: float = 32.0  # search the depth scale within [1/span, span] x the alignment's
    scale_per_view: bool = True  # then one factor per view in [1/1.5, 1.5] (tto.scale.fit_view_scales)
    depth_refine: bool = False  # then a per-pixel photometric sweep of the depth (tto.refine)
    refine_span: float = 1.5  # the sweep's band: [1/span, span] x the scale-fitted depth
    refine_steps: int = 41  # candidate factors in the band (odd)
    refine_window: int = 3  # side of the patch the colour error is averaged over (odd)
    refine_smooth: int = 5  # side of the median filter of the per-pixel factors (odd; 1: none)
    free_space: bool = False  # lift only points in front of no other view's surface (opt-in: mixed results)
    free_space_tau: float = 0.05  # "in front": nearer than (1 - tau) x the other view's depth
    free_space_views: int = 1  # dropped when in front in at least this many other views

    def __post_init__(self) -> None:
        from voxeltto.core.config import ConfigError

        if self.schedule not in ("constant", "cosine"):
            raise ConfigError(f"schedule must be 'constant' or 'cosine', got {self.schedule!r}")
        if self.lora_init not in ("random", "gradient"):
            raise ConfigError(f"lora_init must be 'random' or 'gradient', got {self.lora_init!r}")
        if self.rot_loss not in ("angle", "chordal"):
            raise ConfigError(f"rot_loss must be 'angle' or 'chordal', got {self.rot_loss!r}")
        if self.lift_cameras not in ("given", "predicted"):
            raise ConfigError(f"lift_cameras must be 'given' or 'predicted', got {self.lift_cameras!r}")
        if self.scale_fit not in ("rgb", "depth", "rgb+depth", "none"):
            raise ConfigError(f"scale_fit must be rgb, depth, rgb+depth or none, got {self.scale_fit!r}")
        if not self.scale_span > 1:
            raise ConfigError(f"scale_span must be > 1, got {self.scale_span}")
        if not self.refine_span > 1:
            raise ConfigError(f"refine_span must be > 1, got {self.refine_span}")
        if self.refine_steps < 3 or self.refine_steps % 2 == 0:
            raise ConfigError(f"refine_steps must be odd and >= 3, got {self.refine_steps}")
        if not 0 < self.free_space_tau < 1:
            raise ConfigError(f"free_space_tau must be in (0, 1), got {self.free_space_tau}")
        if self.free_space_views < 1:
            raise ConfigError(f"free_space_views must be >= 1, got {self.free_space_views}")
        for name in ("refine_window", "refine_smooth"):
            if getattr(self, name) < 1 or getattr(self, name) % 2 == 0:
                raise ConfigError(f"{name} must be odd and >= 1, got {getattr(self, name)}")


@register_preset("default")
def _default() -> TTOConfig:
    return TTOConfig()


@register_preset("test")
def _test() -> TTOConfig:
    """Tiny random models in tests: more steps, larger steps."""
    return TTOConfig(steps=50, lr=1e-2, progress=False)
