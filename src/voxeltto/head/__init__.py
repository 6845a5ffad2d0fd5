"""Voxel-aligned Gaussian head: feature DPT, lift, voxelize, sparse U-Net, self-splitting decoder.

The spatial tiling of large grids (the U-Net and decoder run tile by tile) is
:mod:`voxeltto.head.tiling`."""

from .config import DecoderConfig, FeatureDPTConfig, HeadConfig, UNetConfig, VoxelConfig
from .decoder import DecodedGaussians, SelfSplittingDecoder
from .feature_dpt import FeatureDPT
from .head import HeadOutput, VoxelHead
from .lift import PointCloud, confidence_to_weight, lift_points
from .normalize import gaussians_to_user, normalize_cameras, transform_gaussians
from .unet import SparseUNet
from .voxelize import VoxelAccumulator, Voxels, lift_and_voxelize, voxelize

__all__ = [
    "DecodedGaussians", "DecoderConfig", "FeatureDPT", "FeatureDPTConfig", "HeadConfig", "HeadOutput",
    "PointCloud", "SelfSplittingDecoder", "SparseUNet", "UNetConfig", "VoxelAccumulator", "VoxelConfig",
    "VoxelHead", "Voxels", "confidence_to_weight", "gaussians_to_user", "lift_and_voxelize", "lift_points",
    "normalize_cameras", "transform_gaussians", "voxelize",
]
