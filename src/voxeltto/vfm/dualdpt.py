"""DA3's DualDPT head: depth + confidence at full resolution, ray map + confidence at 8/14.

Input: the four out layers' patch features (B, S, h*w, 2C). Each is LayerNorm-ed, projected
(1x1), given the UV embedding, resized (x4, x2, x1, /2) and fused by two independent RefineNet
chains. Main: conv -> bilinear to H x W -> UV embedding -> conv/ReLU/conv -> depth = exp,
conf = exp + 1. Aux: five convs -> UV embedding -> conv/LN/ReLU/conv -> ray (6, linear),
ray_conf = exp + 1, at the finest fusion level (8 x the patch grid).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .dpt_blocks import (
    FusionBlock,
    Permute,
    activate,
    interpolate,
    make_projections,
    make_resizers,
    make_scratch,
    uv_pos_embed,
)

__all__ = ["DualDPT"]


class DualDPT(nn.Module):
    def __init__(self, dim_in: int, features: int, out_channels: list[int], patch_size: int = 14,
                 aux_levels: int = 4) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.norm = nn.LayerNorm(dim_in)
        self.projects = make_projections(dim_in, out_channels)
        self.resize_layers = make_resizers(out_channels)
        s = self.scratch = make_scratch(out_channels, features)
        for name in ("refinenet", "refinenet_aux"):
            for i in (1, 2, 3, 4):
                key = name.replace("refinenet", f"refinenet{i}")
                setattr(s, key, FusionBlock(features, has_residual=i != 4))
        f1, f2 = features, 32
        s.output_conv1 = nn.Conv2d(f1, f1 // 2, 3, 1, 1)
        # in-place ReLUs after the full-resolution convs save one full-resolution buffer
        s.output_conv2 = nn.Sequential(nn.Conv2d(f1 // 2, f2, 3, 1, 1), nn.ReLU(inplace=True),
                                       nn.Conv2d(f2, 2, 1))
        # DA3 keeps one aux pre-head per pyramid level but returns only the finest; the coarser
        # ones exist for checkpoint compatibility and are not run.
        s.output_conv1_aux = nn.ModuleList(
            nn.Sequential(nn.Conv2d(f1, f1 // 2, 3, 1, 1), nn.Conv2d(f1 // 2, f1, 3, 1, 1),
                          nn.Conv2d(f1, f1 // 2, 3, 1, 1), nn.Conv2d(f1 // 2, f1, 3, 1, 1),
                          nn.Conv2d(f1, f1 // 2, 3, 1, 1))
            for _ in range(aux_levels)
        )
        s.output_conv2_aux = nn.ModuleList(
            nn.Sequential(nn.Conv2d(f1 // 2, f2, 3, 1, 1), Permute((0, 2, 3, 1)), nn.LayerNorm(f2),
                          Permute((0, 3, 1, 2)), nn.ReLU(inplace=True), nn.Conv2d(f2, 7, 1))
            for _ in range(aux_levels)
        )

    def _pe(self, x: Tensor, H: int, W: int) -> Tensor:
        return x + uv_pos_embed(x.shape[1], x.shape[-2], x.shape[-1], W / H, x.dtype, x.device)[None]

    def _forward_chunk(self, feats: list[Tensor], H: int, W: int) -> dict[str, Tensor]:
        ph, pw = H // self.patch_size, W // self.patch_size
        s = self.scratch
        levels = []
        for k, x in enumerate(feats):
            B, _, C = x.shape
            x = self.norm(x).permute(0, 2, 1).reshape(B, C, ph, pw)
            x = self.resize_layers[k](self._pe(self.projects[k](x), H, W))
            levels.append(x)
        l1, l2, l3, l4 = (getattr(s, f"layer{i}_rn")(levels[i - 1]) for i in (1, 2, 3, 4))

        out = s.refinenet4(l4, size=l3.shape[2:])
        aux = s.refinenet4_aux(l4, size=l3.shape[2:])
        out = s.refinenet3(out, l3, size=l2.shape[2:])
        aux = s.refinenet3_aux(aux, l3, size=l2.shape[2:])
        out = s.refinenet2(out, l2, size=l1.shape[2:])
        aux = s.refinenet2_aux(aux, l2, size=l1.shape[2:])
        out = s.output_conv1(s.refinenet1(out, l1))
        aux = s.output_conv1_aux[-1](s.refinenet1_aux(aux, l1))

        out = self._pe(interpolate(out, (ph * self.patch_size, pw * self.patch_size)), H, W)
        main = s.output_conv2(out).permute(0, 2, 3, 1)
        aux = s.output_conv2_aux[-1](self._pe(aux, H, W)).permute(0, 2, 3, 1)
        return {
            "depth": activate(main[..., 0], "exp"),
            "depth_conf": activate(main[..., 1], "expp1"),
            "ray": aux[..., :6],
            "ray_conf": activate(aux[..., 6], "expp1"),
        }

    def forward(self, feats: list[Tensor], H: int, W: int, chunk: int | None = 8) -> dict[str, Tensor]:
        """feats: 4 x (B, S, h*w, 2C) -> depth, depth_conf (B, S, H, W), ray (B, S, h8, w8, 6),
        ray_conf (B, S, h8, w8); views in chunks of ``chunk`` (None: all at once)."""
        B, S = feats[0].shape[:2]
        flat = [f.reshape(B * S, *f.shape[2:]) for f in feats]
        n = B * S
        step = n if chunk is None or chunk >= n else chunk
        parts = [self._forward_chunk([f[a:a + step] for f in flat], H, W) for a in range(0, n, step)]
        if len(parts) == 1:
            return {k: v.reshape(B, S, *v.shape[1:]) for k, v in parts[0].items()}
        return {k: torch.cat([p[k] for p in parts], dim=0).reshape(B, S, *parts[0][k].shape[1:])
                for k in parts[0]}
