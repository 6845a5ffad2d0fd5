"""Camera decoder: last out layer's camera token (B, N, 2C) -> DA3 pose encoding (B, N, 9)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["CameraDecoder"]


class CameraDecoder(nn.Module):
    def __init__(self, dim_in: int) -> None:
        super().__init__()
        self.backbone = nn.Sequential(nn.Linear(dim_in, dim_in), nn.ReLU(),
                                      nn.Linear(dim_in, dim_in), nn.ReLU())
        self.fc_t = nn.Linear(dim_in, 3)
        self.fc_qvec = nn.Linear(dim_in, 4)
        self.fc_fov = nn.Sequential(nn.Linear(dim_in, 2), nn.ReLU())

    def forward(self, cam_token: Tensor) -> Tensor:
        """-> [t_c2w (3), quat xyzw (4), fov_h, fov_w], not normalised (as DA3)."""
        B, N = cam_token.shape[:2]
        f = self.backbone(cam_token.reshape(B * N, -1)).float()
        return torch.cat([self.fc_t(f), self.fc_qvec(f), self.fc_fov(f)], dim=-1).reshape(B, N, 9)
