"""TTO settings (documented defaults)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from voxeltto.core.config import Config, ConfigError, register_preset
from voxeltto.vfm.lora import lora_block_ids

__all__ = ["TTOConfig", "PAPER_CHOICES"]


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

    The ``paper`` preset (``TTOConfig.preset("paper")``, :data:`PAPER_CHOICES`) is the paper's
    route: trace rotation loss (``rot_loss="chordal"``), SmoothL1 on the normalised w2c
    translations and on the raw pixel intrinsics, the paper's layer placement, the adapters after
    the last step, the lift with the adapted predicted cameras and none of the additions above.
    """

    steps: int = 20
    """Adam steps on the adapters (the paper's budget)"""
    lr: float = 1e-3
    """Adam learning rate of the adapters."""
    rank: int = 8
    """LoRA rank."""
    alpha: float | None = None
    """LoRA scale alpha / rank (None: 1)"""
    lora_init: Literal["random", "gradient"] = "random"
    """LoRA down-projections A: "random" (kaiming-uniform) or "gradient" (the top-rank right-singular
    vectors of the first step's loss gradient w.r.t. each adapted qkv weight; no extra pass)"""
    train_A: bool = True
    """False: only the up-projections B are fitted (A stays at its init)"""
    blocks: list[int] | None = None
    """Adapted blocks, 0-based (None: the ``lora_layers`` placement)"""
    lora_layers: Literal["alternating", "paper"] = "alternating"
    """Named placement of the adapters when ``blocks`` is None (vfm.lora.lora_block_ids): "alternating":
    blocks alt_start..depth-1, the alternating-attention part (13..39, 27 blocks, for DA3-GIANT);
    "paper": the paper's "layers 13-40 of 40" read as 1-based, i.e. 0-based alt_start-1..depth-1
    (12..39, 28 blocks): also the last per-view block before the camera tokens."""
    rot_loss: Literal["chordal", "angle"] = "chordal"
    """"chordal": 1/(2M) sum [3 - tr(R_p^T R_g)], the paper's rotation loss itself (no separate "trace"
    option: it would be this one), or "angle" (geodesic, steady gradient near the optimum). Default
    chordal since the toggle ablation (docs/paper_fidelity.md, 21 unseen procedural scenes, bundled
    tiny weights): against "angle" translation error 3.05 -> 1.87, test PSNR +0.18 dB, AbsRel -0.011,
    rotation +0.74 deg (the same direction as the previous bundled weights: -1.18, +0.30 dB)."""
    trans_target: Literal["centres", "translations"] = "centres"
    """What L_trans compares, both in the first-camera frame with each set divided by its own mean norm
    (the same number for both choices: |t_i| = |c_i| there): "centres" the camera centres (= the c2w
    translations); "translations" the w2c translations t_i = -R_i c_i (the paper's text read as the
    extrinsics DA3 outputs; rotation errors then enter the translation term too)"""
    lambda_pose: float = 1.0
    """Weight of the pose term (L_rot + w_t L_trans)."""
    w_t: float = 1.0
    """Translation weight inside the pose term."""
    lambda_K: float = 0.1
    """Intrinsics term (0 disables it)"""
    beta_t: float = 0.1
    """SmoothL1 transition of the (unit-mean-distance) translations."""
    beta_K: float = 0.01
    """SmoothL1 transition of the intrinsics (in the units of ``intrinsics_units``)"""
    intrinsics_units: Literal["normalised", "pixels"] = "normalised"
    """L_K's units: "normalised" (fx/W, fy/H, cx/W, cy/H: independent of the resolution) or "pixels" (raw
    fx, fy, cx, cy, as the paper writes it; the term then grows with the image size)"""
    schedule: Literal["constant", "cosine"] = "constant"
    """"constant" or "cosine" (to 0.1 lr over the steps)"""
    keep_best: bool = True
    """End on the adapters with the lowest loss seen (Adam at a high lr oscillates)"""
    early_stop_loss: float = 0.0
    """Stop once the loss is below this (0: never)"""
    early_stop_patience: int = 0
    """Stop after this many steps without a 1% improvement (0: never)"""
    ref_view_strategy: str = "first"
    """Predicted world = input view 0."""
    seed: int = 0
    """LoRA A initialisation."""
    progress: bool = True
    """Tqdm bar with the per-step log."""
    lift_cameras: Literal["given", "predicted"] = "given"
    """"given" or "predicted" (see the class docstring)"""
    scale_fit: Literal["rgb", "depth", "rgb+depth", "none"] = "rgb"
    """"rgb", "depth", "rgb+depth" or "none": the consistency terms used."""
    scale_span: float = 32.0
    """Search the depth scale within [1/span, span] x the alignment's."""
    scale_per_view: bool = True
    """Then one factor per view in [1/1.5, 1.5] (tto.scale.fit_view_scales)"""
    depth_refine: bool = False
    """Then a per-pixel photometric sweep of the depth (tto.refine)"""
    refine_span: float = 1.5
    """The sweep's band: [1/span, span] x the scale-fitted depth."""
    refine_steps: int = 41
    """Candidate factors in the band (odd)"""
    refine_window: int = 3
    """Side of the patch the colour error is averaged over (odd)"""
    refine_smooth: int = 5
    """Side of the median filter of the per-pixel factors (odd; 1: none)"""
    free_space: bool = False
    """Lift only points in front of no other view's surface (opt-in: mixed results)"""
    free_space_tau: float = 0.05
    """"in front": nearer than (1 - tau) x the other view's depth."""
    free_space_views: int = 1
    """Dropped when in front in at least this many other views."""

    def __post_init__(self) -> None:
        self.check_choices()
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


    def window_only(self) -> TTOConfig:
        """These settings for one window of a long sequence: the TTO and its window-wide
        depth-scale fit (each window's alignment puts its depth on its own scale), without the
        lift preparation that runs once over all views (per-view factors, refinement, free-space
        filter: :func:`voxeltto.tto.prepare_lift_over`)."""
        return self.replace(scale_per_view=False, depth_refine=False, free_space=False)

    def adapted_blocks(self, vfm_cfg) -> list[int]:
        """0-based indices of the blocks TTO adapts in a VFM of config ``vfm_cfg`` (a DA3Config):
        ``blocks`` when set, else the ``lora_layers`` placement (:func:`voxeltto.vfm.lora.lora_block_ids`)."""

        if self.blocks is not None:
            return list(self.blocks)
        return lora_block_ids(vfm_cfg, self.lora_layers)


@register_preset("default")
def _default() -> TTOConfig:
    return TTOConfig()


@register_preset("test")
def _test() -> TTOConfig:
    """Tiny random models in tests: more steps, larger steps."""
    return TTOConfig(steps=50, lr=1e-2, progress=False)


# The fields the ``paper`` preset fixes to the paper's choice (field -> value; lora_init, train_A,
# depth_refine and free_space equal the defaults already, pinned so a default change cannot move the
# paper route); every other field keeps its default and is ours or not stated in the paper
# (docs/paper_fidelity.md lists them).
PAPER_CHOICES: dict[str, object] = {
    "rot_loss": "chordal",  # (1/2M) sum_i (3 - tr(R_p,i^T R_g,i))
    "trans_target": "translations",  # SmoothL1 on the translations, each set over its own mean norm
    "beta_t": 1.0,  # "SmoothL1" with no transition stated: the standard (torch default) beta = 1
    "intrinsics_units": "pixels",  # SmoothL1 on raw (fx, fy, cx, cy)
    "beta_K": 1.0,  # as beta_t
    "lora_layers": "paper",  # layers 13-40 of 40 (1-based): 0-based 12..39 for DA3-GIANT
    "keep_best": False,  # the adapters after the 20 steps
    "lift_cameras": "predicted",  # the head lifts with the TTO-adapted predicted cameras
    "scale_fit": "none",  # no depth-scale fit to the given cameras
    "scale_per_view": False,  # no per-view scale factors
    "depth_refine": False,  # no photometric depth refinement
    "free_space": False,  # no free-space filter
    "lora_init": "random",  # plain LoRA init: random A, zero B
    "train_A": True,  # both LoRA factors are fitted
}


@register_preset("paper")
def _paper() -> TTOConfig:
    """The paper's TTO route: its losses, LoRA placement and lift, none of our additions.

    Not stated in the paper (as far as the notes go) and so left at our defaults: steps 20 is the
    paper's budget; lr, rank, alpha, the loss weights lambda_pose / w_t / lambda_K, the constant
    schedule, ref_view_strategy="first" and the seed are ours (docs/paper_fidelity.md).
    """
    return TTOConfig(**PAPER_CHOICES)
