"""The voxel-aligned Gaussian head: feature DPT -> lift -> voxelize -> sparse U-Net -> decoder."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from voxeltto.core.cameras import Cameras

from .config import HeadConfig
from .decoder import DecodedGaussians, SelfSplittingDecoder
from .feature_dpt import FeatureDPT
from .lift import pixel_footprint
from .sparse import SparseTensor
from .unet import SparseUNet
from .voxelize import Voxels, lift_and_voxelize

__all__ = ["VoxelHead", "HeadOutput", "voxel_inputs"]


@dataclass
class HeadOutput:
    """voxels: the aggregated voxels (normalised units); decoded: Gaussians + their parent voxel;
    pixel_feats: (N, C_f, H, W) feature-DPT output."""

    voxels: Voxels
    decoded: DecodedGaussians
    pixel_feats: Tensor


def voxel_inputs(v: Voxels) -> Tensor:
    """(V, C_f + 7) U-Net input: feature, colour, x_v inside its voxel (in [-0.5, 0.5]), k_v."""
    corner = v.coords.to(v.centers.dtype) * v.voxel_size
    local = (v.centers - corner) / v.voxel_size - 0.5
    return torch.cat([v.feats, v.colors, local, v.conf[:, None]], dim=1)


class VoxelHead(nn.Module):
    def __init__(self, cfg: HeadConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.feature_dpt = FeatureDPT(cfg.dpt)
        self.unet = SparseUNet(cfg.dpt.feature_dim + 7, cfg.unet)
        self.decoder = SelfSplittingDecoder(cfg.unet.channels[0], cfg.decoder)

    def resolve_voxel_size(self, depth: Tensor, cameras: Cameras, user_scale: float | None = None) -> float:
        """The voxel edge in the frame of ``depth`` / ``cameras``: ``voxel.voxel_size`` itself, or with
        ``voxel.size_unit="footprint"`` that many times the median pixel footprint of the valid pixels,
        or with ``"metric"`` a length in the user's units (metres for metric cameras), times
        ``user_scale`` (the user -> head frame scale of a run with given cameras); without one (no
        given cameras: no units to be metric in) the frame's length, as ``"frame"``."""
        c = self.cfg.voxel
        if c.size_unit == "frame" or (c.size_unit == "metric" and user_scale is None):
            return float(c.voxel_size)
        if c.size_unit == "metric":
            if not user_scale > 0:
                raise ValueError(f"user_scale must be positive, got {user_scale}")
            return float(c.voxel_size * user_scale)
        fp = pixel_footprint(depth.detach(), cameras.K.to(depth))
        ok = torch.isfinite(fp) & (fp > 0)
        if not bool(ok.any()):
            raise ValueError("no valid pixels to lift (all depths non-finite or non-positive)")
        return float(c.voxel_size * fp[ok].median())

    def voxelize(self, pixel_feats: Tensor, images: Tensor, depth: Tensor, conf: Tensor, cameras: Cameras,
                 voxel_size: float | None = None, user_scale: float | None = None) -> Voxels:
        c = self.cfg.voxel
        vs = self.resolve_voxel_size(depth, cameras, user_scale) if voxel_size is None else voxel_size
        return lift_and_voxelize(depth, conf, images, pixel_feats, cameras, vs,
                                 chunk_views=c.chunk_views, conf_percentile=c.conf_percentile,
                                 weighting=c.weighting)

    def refine(self, voxels: Voxels) -> Tensor:
        """(V, channels[0]) U-Net features of the voxels, rows in the voxels' order."""
        x = SparseTensor.from_coords(voxel_inputs(voxels), voxels.coords, backend=self.cfg.unet.backend,
                                     levels=max(8, self.unet.levels))
        return self.unet(x).feats

    def decode(self, feats: Tensor, voxels: Voxels) -> DecodedGaussians:
        return self.decoder(feats, voxels.centers, voxels.colors, voxels.voxel_size, voxels.footprint)

    def forward(self, feats: list[Tensor], images: Tensor, depth: Tensor, conf: Tensor, cameras: Cameras,
                voxel_size: float | None = None, user_scale: float | None = None) -> HeadOutput:
        """feats: 4 x (N, h*w, 2C) VFM patch tokens; images: (N, 3, H, W) in [0, 1];
        depth, conf: (N, H, W) (camera z in the normalised frame, DA3 confidence >= 1);
        cameras: the N cameras in the normalised frame."""
        pixel_feats = self.feature_dpt(feats, images)
        voxels = self.voxelize(pixel_feats, images, depth, conf, cameras, voxel_size, user_scale)
        if len(voxels) == 0:
            raise ValueError("no valid pixels to lift (all depths non-finite or non-positive)")
        return HeadOutput(voxels, self.decode(self.refine(voxels), voxels), pixel_feats)
