"""Evaluation metrics: images (PSNR, SSIM, LPIPS-VGG), depth, pose and surface (Chamfer / DTU)."""

from .chamfer import DTUMask, chamfer_distance, depth_to_points, dtu_chamfer, load_dtu_mask, radius_downsample
from .depth import DELTA_THRESHOLDS, depth_metrics, median_scale, valid_depth_mask
from .image import psnr, rgb_metrics, ssim, ssim_loss
from .lpips import LPIPSVGG, LPIPSWeightsMissing, load_lpips_vgg, lpips_vgg
from .pose import align_poses, pose_errors

__all__ = [
    "DELTA_THRESHOLDS", "DTUMask", "LPIPSVGG", "LPIPSWeightsMissing", "align_poses", "chamfer_distance",
    "depth_metrics", "depth_to_points", "dtu_chamfer", "load_dtu_mask", "load_lpips_vgg", "lpips_vgg",
    "median_scale", "pose_errors", "psnr", "radius_downsample", "rgb_metrics", "ssim", "ssim_loss",
    "valid_depth_mask",
]
