"""Parameter container for DA3-GIANT's Gaussian DPT head (``gs_head.*``).

VoxelTTO predicts Gaussians with its own voxel head, so this head is never run; it exists so
DA3-GIANT checkpoints load with strict key matching (the weights are kept, unused).
"""

from __future__ import annotations

from torch import nn

from .dpt_blocks import FusionBlock, make_projections, make_resizers, make_scratch

__all__ = ["GSHeadWeights"]


class GSHeadWeights(nn.Module):
    def __init__(self, dim_in: int, features: int, out_channels: list[int], output_dim: int = 38) -> None:
        super().__init__()
        self.projects = make_projections(dim_in, out_channels)
        self.resize_layers = make_resizers(out_channels)
        s = self.scratch = make_scratch(out_channels, features)
        for i in (1, 2, 3, 4):
            setattr(s, f"refinenet{i}", FusionBlock(features, has_residual=i != 4))
        s.output_conv1 = nn.Conv2d(features, features // 2, 3, 1, 1)
        s.output_conv2 = nn.Sequential(nn.Conv2d(features // 2, 32, 3, 1, 1), nn.ReLU(),
                                       nn.Conv2d(32, output_dim, 1))
        self.images_merger = nn.Sequential(
            nn.Conv2d(3, features // 8, 3, 1, 1), nn.GELU(),
            nn.Conv2d(features // 8, features // 4, 3, 1, 1), nn.GELU(),
            nn.Conv2d(features // 4, features // 2, 3, 1, 1),
        )

    def forward(self, *args, **kwargs):
        raise NotImplementedError("DA3's Gaussian head is not implemented; VoxelTTO uses its own head")
