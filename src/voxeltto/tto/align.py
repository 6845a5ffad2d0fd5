"""Alignment before the TTO loss: both trajectories in their first camera's frame, unit scale.

Predicted and given cameras live in different gauges (DA3 predicts in its reference view's
frame, at an arbitrary scale). Each set is expressed relative to its own first camera (which
becomes the identity) and its camera centres are divided by their mean distance from it,
computed separately for the prediction and for the given cameras. Rotations, centres and so
the loss are then invariant to a global Sim(3) of either set. The same convention as
:func:`voxeltto.core.geometry.normalize_to_first_camera`, written here differentiably and for
(..., 4, 4) or (..., 3, 4) inputs.
"""

from __future__ import annotations

import torch
from torch import Tensor

from voxeltto.core.geometry import Sim3, check_shape, rotation_angle_deg

__all__ = ["to_homogeneous", "first_camera_frame", "pose_errors"]


def to_homogeneous(w2c: Tensor) -> Tensor:
    """(..., 3, 4) or (..., 4, 4) -> (..., 4, 4)."""
    if w2c.shape[-2:] == (4, 4):
        return w2c
    check_shape("extrinsics", w2c, 3, 4)
    bottom = torch.zeros(w2c.shape[:-2] + (1, 4), dtype=w2c.dtype, device=w2c.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([w2c, bottom], dim=-2)


def first_camera_frame(w2c: Tensor, eps: float = 1e-8) -> tuple[Tensor, Tensor, Sim3]:
    """w2c (M, 3|4, 4) -> (R (M, 3, 3) rotations relative to camera 0, c (M, 3) unit-mean-distance
    camera centres in camera 0's frame, Sim3 world -> that normalised frame).

    R_i' = R_i R_0^T; c_i' = R_0 (c_i - c_0) / mean_j |R_0 (c_j - c_0)|. With coincident centres
    the scale stays 1 (no baseline to normalise).
    """
    w2c = to_homogeneous(w2c)
    if w2c.dim() != 3:
        raise ValueError(f"extrinsics must be (M, 4, 4), got {tuple(w2c.shape)}")
    R = w2c[:, :3, :3]
    t = w2c[:, :3, 3]
    c = -(R.transpose(-1, -2) @ t[..., None])[..., 0]  # world camera centres
    R0, c0 = R[0], c[0]
    c_rel = (c - c0) @ R0.transpose(-1, -2)
    # camera 0 sits at the origin and counts as 0 in the mean; the tiny offset only keeps the
    # gradient finite for a centre that coincides with camera 0's
    dist = torch.sqrt((c_rel[1:] * c_rel[1:]).sum(-1) + 1e-20).sum() / w2c.shape[0]
    scale = torch.where(dist > 10 * eps, 1.0 / dist, torch.ones_like(dist))
    R_rel = R @ R0.transpose(-1, -2)
    # world -> normalised: x' = s R0 (x - c0)
    sim = Sim3(scale.detach(), R0.detach(), (-scale * (R0 @ c0)).detach())
    return R_rel, c_rel * scale, sim


def pose_errors(pred_w2c: Tensor, gt_w2c: Tensor) -> tuple[Tensor, Tensor]:
    """Per-view errors after the TTO alignment: (rot_err_deg (M,), trans_err (M,)).

    Rotation: geodesic angle between the first-camera-relative rotations. Translation: distance
    between the unit-mean-distance camera centres (dimensionless: 1 = the mean baseline).
    """
    Rp, cp, _ = first_camera_frame(pred_w2c.detach().double())
    Rg, cg, _ = first_camera_frame(gt_w2c.detach().double().to(pred_w2c.device))
    if Rp.shape != Rg.shape:
        raise ValueError(f"predicted ({Rp.shape[0]}) and given ({Rg.shape[0]}) view counts differ")
    return rotation_angle_deg(Rp, Rg).float(), (cp - cg).norm(dim=-1).float()
