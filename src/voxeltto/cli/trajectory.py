"""Smooth camera paths for fly-through videos: an orbit around the scene, or an interpolation
through the given views (rotations by slerp, centres by Catmull-Rom, intrinsics linearly)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from voxeltto.core import Cameras, look_at_w2c, make_w2c, quat_to_rotmat, rotmat_to_quat
from voxeltto.core.errors import InputError

__all__ = ["orbit_trajectory", "interpolate_trajectory", "slerp", "focus_point"]


def _perpendicular(v: Tensor) -> Tensor:
    """A unit vector perpendicular to ``v`` (3,)."""
    x = torch.linalg.cross(torch.tensor([1.0, 0, 0], dtype=v.dtype), v)
    if float(x.norm()) < 1e-9:
        x = torch.linalg.cross(torch.tensor([0, 0, 1.0], dtype=v.dtype), v)
    return x / x.norm()


def focus_point(cameras: Cameras) -> Tensor:
    """(3,) point closest (least squares) to all optical axes; the centroid when they are parallel."""
    c = cameras.centers.double()
    d = cameras.R[:, 2, :].double()  # optical axes in world space
    A = torch.eye(3, dtype=torch.float64)[None] - d[:, :, None] * d[:, None, :]
    M, b = A.sum(0), (A @ c[..., None]).sum(0)[:, 0]
    if len(cameras) < 2 or torch.linalg.cond(M) > 1e6:
        return c.mean(0).to(cameras.dtype)
    return torch.linalg.solve(M, b).to(cameras.dtype)


def orbit_trajectory(cameras: Cameras, n_frames: int = 60, *, center: Tensor | None = None) -> Cameras:
    """A full circle around ``center`` (default :func:`focus_point`) at the views' mean distance and
    height, in the plane orthogonal to their mean up vector; intrinsics of the first view."""
    if n_frames < 2:
        raise InputError(f"a trajectory needs at least 2 frames, got {n_frames}")
    cams = cameras.to(dtype=torch.float64)
    ctr = (focus_point(cams) if center is None else center.double())
    down = cams.R[:, 1, :].mean(0)
    down = down / down.norm().clamp_min(1e-12)
    rel = cams.centers - ctr
    h = (rel @ down).mean()
    radial = rel - (rel @ down)[:, None] * down
    radius = radial.norm(dim=-1).mean().clamp_min(1e-6)
    e1 = radial[0] / radial[0].norm().clamp_min(1e-12) if float(radial[0].norm()) > 1e-9 else \
        _perpendicular(down)
    e2 = torch.linalg.cross(down, e1)
    w2c = []
    for k in range(n_frames):
        a = 2 * math.pi * k / n_frames
        eye = ctr + h * down + radius * (math.cos(a) * e1 + math.sin(a) * e2)
        w2c.append(look_at_w2c(eye, ctr, up=-down))
    K = cams.K[:1].expand(n_frames, -1, -1).clone()
    return Cameras(torch.stack(w2c), K, cams.height, cams.width).to(dtype=cameras.dtype)


def slerp(q0: Tensor, q1: Tensor, t: float) -> Tensor:
    """Spherical interpolation of unit quaternions (4,) wxyz along the shorter arc."""
    dot = float((q0 * q1).sum())
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + t * (q1 - q0)
        return q / q.norm()
    th = math.acos(min(1.0, dot))
    return (math.sin((1 - t) * th) * q0 + math.sin(t * th) * q1) / math.sin(th)


def interpolate_trajectory(cameras: Cameras, n_frames: int = 60) -> Cameras:
    """A path through the views in their order, passing exactly through each one."""
    if len(cameras) < 2:
        raise InputError("--trajectory interpolate needs at least 2 cameras")
    if n_frames < len(cameras):
        raise InputError(f"need at least one frame per camera ({len(cameras)}), got {n_frames}")
    cams = cameras.to(dtype=torch.float64)
    q = rotmat_to_quat(cams.R.transpose(-1, -2))  # camera-to-world rotations
    c = cams.centers
    m = len(cams)
    w2c, K = [], []
    for k in range(n_frames):
        s = k * (m - 1) / (n_frames - 1)
        i = min(int(s), m - 2)
        t = s - i
        p0, p1, p2, p3 = c[max(i - 1, 0)], c[i], c[i + 1], c[min(i + 2, m - 1)]
        t2, t3 = t * t, t * t * t
        eye = 0.5 * ((2 * p1) + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t2
                     + (-p0 + 3 * p1 - 3 * p2 + p3) * t3)
        Rc2w = quat_to_rotmat(slerp(q[i], q[i + 1], t))
        R = Rc2w.T
        w2c.append(make_w2c(R, -R @ eye))
        K.append((1 - t) * cams.K[i] + t * cams.K[i + 1])
    return Cameras(torch.stack(w2c), torch.stack(K), cams.height, cams.width).to(dtype=cameras.dtype)
