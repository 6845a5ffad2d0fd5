"""The trainable feature DPT: the VFM's four out layers -> dense features at input resolution.

Built like DA3's own DPT from the shared blocks in :mod:`voxeltto.vfm.dpt_blocks` (LayerNorm,
1x1 projections, UV embedding, x4/x2/x1//2 resizers, RefineNet fusion), but separate from the
frozen one, with one output branch and a full-resolution RGB branch (the token grid is 14x
coarser than the pixels whose colours and edges the Gaussians must reproduce).

Where the work happens (why): the fusion ends at 8x the token grid (296 x 296 for 518 px). The
output branch's 3x3 conv (f -> f/2, as DA3's own ``output_conv1``) and the 1x1 to
``feature_dim`` run there; the result is bilinearly upsampled to H x W, and only cheap layers run
at full resolution: the RGB branch (3 -> c -> c, 3x3) and a 1x1 fuse of [upsampled features, RGB
branch], added residually. A 3x3 conv on the concatenated
full-resolution map (the previous layout) cost ~100 GFLOP per 518 px view at da3-base, more than
the whole fusion pyramid.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from voxeltto.vfm.dpt_blocks import (
    FusionBlock,
    interpolate,
    make_projections,
    make_resizers,
    make_scratch,
    uv_pos_embed,
)

from .config import FeatureDPTConfig

__all__ = ["FeatureDPT"]


class FeatureDPT(nn.Module):
    def __init__(self, cfg: FeatureDPTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        f = cfg.features
        self.norm = nn.LayerNorm(cfg.dim_in)
        self.projects = make_projections(cfg.dim_in, cfg.out_channels)
        self.resize_layers = make_resizers(cfg.out_channels)
        self.scratch = make_scratch(cfg.out_channels, f)
        self.fusion = nn.ModuleList(FusionBlock(f, has_residual=i != 3) for i in range(4))
        self.image_branch = nn.Sequential(
            nn.Conv2d(3, cfg.image_channels, 3, 1, 1), nn.ReLU(),
            nn.Conv2d(cfg.image_channels, cfg.image_channels, 3, 1, 1),
        )
        # at the fusion resolution (8x the token grid): 3x3 f -> f/2, ReLU, 1x1 -> feature_dim
        h = max(1, f // 2)
        self.out = nn.Sequential(nn.Conv2d(f, h, 3, 1, 1), nn.ReLU(), nn.Conv2d(h, cfg.feature_dim, 1))
        # at full resolution: 1x1 over [upsampled features, RGB branch], added to the features
        self.fuse = nn.Conv2d(cfg.feature_dim + cfg.image_channels, cfg.feature_dim, 1)

    def _pe(self, x: Tensor, H: int, W: int) -> Tensor:
        return x + uv_pos_embed(x.shape[1], x.shape[-2], x.shape[-1], W / H, x.dtype, x.device)[None]

    def pyramid(self, feats: list[Tensor], images: Tensor) -> Tensor:
        """The DPT's fused map at its native resolution: (n, f, 8h, 8w) for an h x w token grid."""
        n, _, H, W = images.shape
        p = self.cfg.patch_size
        ph, pw = H // p, W // p
        levels = []
        for k, x in enumerate(feats):
            x = self.norm(x).transpose(1, 2).reshape(n, -1, ph, pw)
            levels.append(self.resize_layers[k](self._pe(self.projects[k](x), H, W)))
        l1, l2, l3, l4 = (getattr(self.scratch, f"layer{i}_rn")(levels[i - 1]) for i in (1, 2, 3, 4))
        y = self.fusion[3](l4, size=l3.shape[2:])
        y = self.fusion[2](y, l3, size=l2.shape[2:])
        y = self.fusion[1](y, l2, size=l1.shape[2:])
        return self.fusion[0](y, l1)

    def output(self, y: Tensor, images: Tensor) -> Tensor:
        """Fused map (n, f, 8h, 8w) + images (n, 3, H, W) -> features (n, C_f, H, W)."""
        H, W = images.shape[-2:]
        y = interpolate(self.out(F.relu(self._pe(y, H, W))), (H, W))
        return y + self.fuse(F.relu(torch.cat([y, self.image_branch(images)], dim=1)))

    def _chunk(self, feats: list[Tensor], images: Tensor) -> Tensor:
        return self.output(self.pyramid(feats, images), images)

    def forward(self, feats: list[Tensor], images: Tensor) -> Tensor:
        """feats: 4 x (N, h*w, 2C) patch tokens; images: (N, 3, H, W) in [0, 1] -> (N, C_f, H, W)."""
        if len(feats) != 4:
            raise ValueError(f"FeatureDPT needs the 4 out-layer features, got {len(feats)}")
        n, _, H, W = images.shape
        p = self.cfg.patch_size
        if H % p or W % p:
            raise ValueError(f"image size {H}x{W} must be a multiple of the patch size {p}")
        for x in feats:
            if x.shape != (n, (H // p) * (W // p), self.cfg.dim_in):
                raise ValueError(
                    f"patch features must be ({n}, {(H // p) * (W // p)}, {self.cfg.dim_in}), "
                    f"got {tuple(x.shape)}"
                )
        step = max(1, self.cfg.chunk)
        return torch.cat([self._chunk([x[a:a + step] for x in feats], images[a:a + step])
                          for a in range(0, n, step)], dim=0)
