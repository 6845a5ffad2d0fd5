"""The normalised scene frame the head works in, and the way back to the user's units.

Voxel size 0.002 (AnySplat's value) only means something in a fixed unit. VoxelTTO defines it:

* **no cameras given**: DA3's prediction frame, taken as is. DA3 predicts first-view-relative
  poses with its scale normalised by training, so the factor to the user's frame is 1.
* **cameras given**: the TTO frame, :func:`voxeltto.core.geometry.normalize_to_first_camera`:
  first camera = identity, translations divided by the mean camera-centre distance. A single
  view (or coincident centres) has no baseline; then the first view's median depth is set to 1.

The mapping user -> normalised is a :class:`Sim3` ``x_n = s R x + t`` kept beside every result;
:func:`gaussians_to_user` applies its inverse so outputs are reported in the user's units.
"""

from __future__ import annotations

import torch
from torch import Tensor

from voxeltto.core.cameras import Cameras
from voxeltto.core.gaussians import Gaussians
from voxeltto.core.geometry import (
    Sim3,
    camera_centers,
    normalize_quat,
    normalize_to_first_camera,
    quat_multiply,
    rotmat_to_quat,
)

__all__ = ["normalize_cameras", "transform_gaussians", "gaussians_to_user"]


def normalize_cameras(cameras: Cameras, depth: Tensor | None = None, *, eps: float = 1e-8
                      ) -> tuple[Cameras, Sim3]:
    """User cameras -> (cameras in the normalised frame, Sim3 user -> normalised).

    The TTO convention (:func:`voxeltto.core.geometry.normalize_to_first_camera`); without a
    baseline (one view, coincident centres) the first view's median ``depth`` (N, H, W), in user
    units, is set to 1 instead.
    """
    w2c, sim = normalize_to_first_camera(cameras.w2c, eps=eps)
    no_baseline = float(camera_centers(w2c).norm(dim=-1).mean()) <= eps
    if no_baseline and depth is not None:
        d0 = depth[0][torch.isfinite(depth[0]) & (depth[0] > 0)]
        if d0.numel():
            eye = torch.eye(3, dtype=w2c.dtype, device=w2c.device)
            unit = Sim3(1.0 / d0.median().to(w2c), eye, torch.zeros(3, dtype=w2c.dtype, device=w2c.device))
            sim = unit.compose(sim)
            w2c = unit.apply_w2c(w2c)
    return Cameras(w2c, cameras.K.clone(), cameras.height, cameras.width), sim


def transform_gaussians(g: Gaussians, sim: Sim3) -> Gaussians:
    """Gaussians moved by ``x -> s R x + t``: means mapped, rotations composed, scales times s."""
    s = sim.s.to(g.means)
    R = sim.R.to(g.means)
    q = rotmat_to_quat(R)
    quats = quat_multiply(q.expand_as(g.quats), normalize_quat(g.quats))
    return Gaussians(sim.apply_points(g.means), quats, g.scales * s, g.opacities, g.sh)


def gaussians_to_user(g: Gaussians, sim: Sim3) -> Gaussians:
    """Normalised-frame Gaussians -> user units, ``sim`` being user -> normalised.

    Higher SH bands are not rotated, so view-dependent colour is exact only when the rotation is
    the identity (the DA3 frame, or a first camera without rotation); the DC band always is.
    """
    return transform_gaussians(g, sim.inverse())
