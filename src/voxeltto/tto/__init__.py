"""Pose-supervised test-time optimisation (TTO) of the VFM's LoRA adapters."""

from .align import first_camera_frame, pose_errors
from .config import TTOConfig
from .loop import TTOResult, align_to_user, gaussians_after_tto, optimize, pred_to_user_sim, run_tto
from .losses import intrinsics_loss, rotation_loss, translation_loss, tto_loss

__all__ = [
    "TTOConfig", "TTOResult", "align_to_user", "first_camera_frame", "gaussians_after_tto",
    "intrinsics_loss", "optimize", "pose_errors", "pred_to_user_sim", "rotation_loss", "run_tto",
    "translation_loss", "tto_loss",
]
