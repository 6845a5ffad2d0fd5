"""The trainable feature DPT: the VFM's four out layers -> dense features at input resolution.

Built like DA3's own DPT from the shared blocks in :mod:`voxeltto.vfm.dpt_blocks` (LayerNorm,
1x1 projections, UV embedding, x4/x2/x1//2 resizers, RefineNet fusion), but separate from the
frozen one, with one output branch and a full-resolution RGB branch (the token grid is 14x
coarser than the pixels whose colours and edges the Gaussians must reproduce).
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
        self.out = nn.Sequential(
            nn.Conv2d(f + cfg.image_channels, f, 3, 1, 1), nn.ReLU(), nn.Conv2d(f, cfg.feature_dim, 1),
        )

    def _pe(self, x: Tensor, H: int, W: int) -> Tensor:
        return x + uv_pos_embed(x.shape[1], x.shape[-2], x.shape[-1], W / H, x.dtype, x.device)[None]

    def _chunk(self, feats: list[Tensor], images: Tensor) -> Tensor:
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
        y = self.fusion[0](y, l1)
        y = self._pe(interpolate(y, (H, W)), H, W)
        return self.out(torch.cat([F.relu(y), self.image_branch(images)], dim=1))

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
