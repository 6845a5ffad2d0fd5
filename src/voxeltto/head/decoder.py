"""Self-splitting decoder: every voxel feature -> n Gaussians (n = 1, 2 or 4).

Two branches per voxel, each an MLP whose last layer starts at zero, so the untrained head
outputs exactly its prior and already renders the lifted colour point cloud:

* geometry -> per child: centre offset, rotation, scale, opacity.
  centre = x_v + B s tanh(o + atanh(p_k / B)) (|offset| <= B voxels per axis, prior p_k: small
  fixed offsets that tell the children apart, so they can diverge under training);
  scale = u (lo + (hi - lo) sigmoid(r + b)) (bounded; u = the voxel size s, or with
  ``scale_unit="footprint"`` the voxel's mean pixel footprint u_v; prior ``scale_prior_voxels`` u);
  opacity = sigmoid(r + logit(prior)); rotation = normalise((1, 0, 0, 0) + r).
* appearance -> SH of degree d; the DC band starts at the voxel's mean colour a_v.

Gaussians come out voxel-major: rows v*n .. v*n + n - 1 belong to voxel v.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from voxeltto.core.gaussians import Gaussians
from voxeltto.core.sh import num_sh_bases, rgb_to_sh

from .config import DecoderConfig

__all__ = ["SelfSplittingDecoder", "DecodedGaussians", "split_prior_offsets"]

_GEOM = 3 + 4 + 3 + 1  # offset, quaternion, scale, opacity


def split_prior_offsets(n: int) -> Tensor:
    """(n, 3) unit-free directions of the children at init: none, an antipodal pair, a tetrahedron."""
    if n == 1:
        return torch.zeros(1, 3)
    if n == 2:
        return torch.tensor([[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0]]) / math.sqrt(3.0)
    if n == 4:
        tet = [[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]]
        return torch.tensor(tet) / math.sqrt(3.0)
    raise ValueError(f"gaussians per voxel must be 1, 2 or 4, got {n}")


@dataclass
class DecodedGaussians:
    """gaussians: (V n) Gaussians; voxel: (V n,) int64 index of the parent voxel; child: (V n,) in 0..n-1."""

    gaussians: Gaussians
    voxel: Tensor
    child: Tensor


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    last = nn.Linear(h, o)
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    return nn.Sequential(nn.Linear(i, h), nn.GELU(), nn.Linear(h, h), nn.GELU(), last)


class SelfSplittingDecoder(nn.Module):
    def __init__(self, in_dim: int, cfg: DecoderConfig) -> None:
        super().__init__()
        self.cfg = cfg
        n = cfg.gaussians_per_voxel
        self.k = num_sh_bases(cfg.sh_degree)
        self.geometry = _mlp(in_dim, cfg.hidden, n * _GEOM)
        self.appearance = _mlp(in_dim, cfg.hidden, n * self.k * 3)
        spread = cfg.split_spread_voxels / cfg.offset_voxels
        self.register_buffer("offset_bias", torch.atanh(split_prior_offsets(n) * spread), persistent=False)
        lo, hi, p = cfg.scale_min_voxels, cfg.scale_max_voxels, cfg.scale_prior_voxels
        self.scale_bias = math.log((p - lo) / (hi - p))
        self.opacity_bias = math.log(cfg.opacity_prior / (1 - cfg.opacity_prior))

    def forward(self, feats: Tensor, centers: Tensor, colors: Tensor, voxel_size: float,
                footprint: Tensor | None = None) -> DecodedGaussians:
        """feats: (V, C); centers x_v: (V, 3); colors a_v: (V, 3) in [0, 1]; voxel_size s;
        footprint u_v: (V,) mean pixel footprints (needed with ``scale_unit="footprint"``)."""
        cfg = self.cfg
        V, n, s = feats.shape[0], cfg.gaussians_per_voxel, float(voxel_size)
        if cfg.scale_unit == "footprint":
            if footprint is None or footprint.shape != (V,):
                raise ValueError("decoder.scale_unit='footprint' needs each voxel's pixel footprint (V,): "
                                 "voxelize points lifted by lift_points")
            unit = footprint.detach().to(feats)[:, None, None]
        else:
            unit = s
        g = self.geometry(feats).view(V, n, _GEOM)
        off, q, sc, op = g[..., :3], g[..., 3:7], g[..., 7:10], g[..., 10]
        B = cfg.offset_voxels
        means = centers[:, None] + (B * s) * torch.tanh(off + self.offset_bias.to(off))
        quats = q + torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=q.dtype, device=q.device)
        quats = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        lo, hi = cfg.scale_min_voxels, cfg.scale_max_voxels
        scales = unit * (lo + (hi - lo) * torch.sigmoid(sc + self.scale_bias))
        opac = torch.sigmoid(op + self.opacity_bias)
        sh = self.appearance(feats).view(V, n, self.k, 3)
        dc = rgb_to_sh(colors)[:, None, None, :]
        sh = torch.cat([sh[:, :, :1] + dc, sh[:, :, 1:]], dim=2)
        dev = feats.device
        return DecodedGaussians(
            Gaussians(means.reshape(V * n, 3), quats.reshape(V * n, 4), scales.reshape(V * n, 3),
                      opac.reshape(V * n), sh.reshape(V * n, self.k, 3)),
            torch.arange(V, device=dev).repeat_interleave(n),
            torch.arange(n, device=dev).repeat(V),
        )
