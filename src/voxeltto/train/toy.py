"""A stand-in task for testing the training machinery without the VFM, head or renderer.

Toy clips: smooth random images (a few sinusoids per channel) whose ground-truth depth is a fixed
function of the image, ``1 + mean over channels``. The toy model has the same split as VoxelTTO:
a frozen "VFM" (a fixed 1x1 convolution predicting ``2 x`` the true depth, i.e. the right shape
in another scale, which the alignment term must absorb) and a small trainable conv net that
predicts the rendered colour and depth. A few thousand parameters; runs in milliseconds.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from voxeltto.core import Cameras, intrinsics_matrix
from voxeltto.data.views import Views

from .losses import TrainPrediction

__all__ = ["toy_views", "ToyTask"]


def toy_views(seed: int, n_frames: int, height: int, width: int) -> Views:
    g = torch.Generator().manual_seed(int(seed))
    y = (torch.arange(height) + 0.5) / height
    x = (torch.arange(width) + 0.5) / width
    yy, xx = torch.meshgrid(y, x, indexing="ij")
    freq = torch.rand(n_frames, 3, 2, 2, generator=g) * 3.0 + 0.5
    phase = torch.rand(n_frames, 3, 2, generator=g) * 2 * math.pi
    amp = torch.rand(n_frames, 3, 2, generator=g) * 0.2 + 0.05
    base = torch.rand(n_frames, 3, 1, 1, generator=g) * 0.4 + 0.3
    arg = (2 * math.pi * (freq[..., 0, None, None] * xx + freq[..., 1, None, None] * yy)
           + phase[..., None, None])
    images = (base + (amp[..., None, None] * torch.sin(arg)).sum(2)).clamp(0, 1)
    depth = 1.0 + images.mean(1)
    depth[:, :1, :2] = 0.0  # a few missing-depth pixels, as real datasets have
    eye = torch.eye(4).expand(n_frames, 4, 4).clone()
    eye[:, 0, 3] = torch.arange(n_frames, dtype=torch.float32) * 0.1
    K = intrinsics_matrix(torch.full((n_frames,), float(width)), torch.full((n_frames,), float(width)),
                          torch.full((n_frames,), width / 2), torch.full((n_frames,), height / 2))
    return Views(images.float(), Cameras(eye, K, height, width), depth.float(),
                 meta={"dataset": "toy", "seed": int(seed)})


class _ToyNet(nn.Module):
    def __init__(self, width: int = 8):
        super().__init__()
        self.conv1 = nn.Conv2d(3, width, 3, padding=1)
        self.conv2 = nn.Conv2d(width, width, 3, padding=1)
        self.out = nn.Conv2d(width, 4, 1)
        self.grad_checkpointing = False

    def _block(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv2(F.relu(self.conv1(x))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.grad_checkpointing and self.training:
            h = checkpoint(self._block, x, use_reentrant=False)
        else:
            h = self._block(x)
        return self.out(h)


class ToyTask(nn.Module):
    """Frozen fixed "VFM" + trainable :class:`_ToyNet`; ``forward(views) -> TrainPrediction``."""

    find_unused_parameters = False

    def __init__(self, width: int = 8):
        super().__init__()
        self.vfm = nn.Conv2d(3, 1, 1)
        with torch.no_grad():
            self.vfm.weight.fill_(2.0 / 3.0)
            self.vfm.bias.fill_(2.0)
        self.vfm.requires_grad_(False)
        self.trainable = _ToyNet(width)

    def set_grad_checkpointing(self, on: bool) -> None:
        self.trainable.grad_checkpointing = bool(on)

    def forward(self, views: Views) -> TrainPrediction:
        x = views.images
        with torch.no_grad():
            vfm_depth = self.vfm(x)[:, 0]
        y = self.trainable(x)
        rgb = torch.sigmoid(y[:, :3])
        depth = F.softplus(y[:, 3]) + 0.1
        return TrainPrediction(rgb=rgb, depth=depth, depth_valid=torch.ones_like(depth, dtype=torch.bool),
                               vfm_depth=vfm_depth)
