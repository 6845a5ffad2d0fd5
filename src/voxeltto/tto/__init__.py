"""Pose-supervised test-time optimisation (TTO) of the VFM's LoRA adapters.

The public entry points, the only names the layers above use (``tests/test_layers.py``):
:func:`run_tto` (TTO, alignment to the given cameras and the lift preparation of one run),
:func:`prepare_lift_over` (the lift preparation of several runs' views at once) and
:func:`head_frame` (the head's frame of a set of cameras), with their settings
(:class:`TTOConfig`, :data:`PAPER_CHOICES`) and result (:class:`TTOResult`).
"""

from .adam import Adam, cosine_lr
from .align import first_camera_frame, pose_errors
from .config import PAPER_CHOICES, TTOConfig
from .loop import (
    TTOResult,
    align_to_user,
    gaussians_after_tto,
    head_frame,
    optimize,
    pred_to_user_sim,
    prepare_lift,
    prepare_lift_over,
    run_tto,
)
from .losses import intrinsics_loss, rotation_loss, translation_loss, tto_loss

__all__ = [
    "PAPER_CHOICES", "Adam", "TTOConfig", "TTOResult", "align_to_user", "cosine_lr", "first_camera_frame",
    "gaussians_after_tto", "head_frame", "intrinsics_loss", "optimize", "pose_errors", "pred_to_user_sim",
    "prepare_lift", "prepare_lift_over", "rotation_loss", "run_tto", "translation_loss", "tto_loss",
]
