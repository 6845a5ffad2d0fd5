"""DA3's 9-d camera encoding, batched and with DA3's exact arithmetic.

``[t_c2w (3), quaternion xyzw (4), fov_h, fov_w]`` of camera-to-world poses, with
fov_h = 2 atan((H/2) / fy), fov_w = 2 atan((W/2) / fx) and the principal point at the image
centre on decoding. Same convention as :meth:`voxeltto.core.Cameras.to_da3_pose_encoding` /
``from_da3_pose_encoding`` (tests hold them together); these versions take (B, N, ...) tensors,
skip validation and reproduce DA3's rounding (quaternion not renormalised, tan clamped).

Note: later DA3 sources (after 0.1.1) name the two fov slots the other way round in the
encoder; the 0.1.1 parity fixtures match the convention above, which is what this module does.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["encoder_pose_encoding", "decode_pose_encoding", "quat_xyzw_to_rotmat", "rotmat_to_quat_xyzw",
           "rigid_inverse"]


def rigid_inverse(T: Tensor) -> Tensor:
    """[R | t] (..., 3 or 4, 4) -> [R^T | -R^T t] with the same number of rows."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    top = torch.cat([Rt, -Rt @ t], dim=-1)
    return torch.cat([top, T[..., 3:, :]], dim=-2)


def quat_xyzw_to_rotmat(q: Tensor) -> Tensor:
    """(..., 4) xyzw, not necessarily unit (scaled by 2 / |q|^2) -> (..., 3, 3)."""
    i, j, k, r = q.unbind(-1)
    s = 2.0 / (q * q).sum(-1)
    m = torch.stack([
        1 - s * (j * j + k * k), s * (i * j - k * r), s * (i * k + j * r),
        s * (i * j + k * r), 1 - s * (i * i + k * k), s * (j * k - i * r),
        s * (i * k - j * r), s * (j * k + i * r), 1 - s * (i * i + j * j),
    ], dim=-1)  # fmt: skip
    return m.reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat_xyzw(R: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 4) xyzw with w >= 0; best-conditioned candidate, not renormalised."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = R.reshape(R.shape[:-2] + (9,)).unbind(-1)
    sq = torch.stack([1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22,
                      1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22], dim=-1)
    q_abs = torch.where(sq > 0, torch.sqrt(sq.clamp_min(0)), torch.zeros_like(sq))
    cands = torch.stack([
        torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
        torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
        torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
        torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1),
    ], dim=-2)  # rows: candidate (w, x, y, z) times 4 * that component
    cands = cands / (2.0 * q_abs[..., None].clamp_min(0.1))
    best = q_abs.argmax(dim=-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q[..., [1, 2, 3, 0]]
    return torch.where(q[..., 3:4] < 0, -q, q)


def encoder_pose_encoding(w2c: Tensor, K: Tensor, hw: tuple[int, int]) -> Tensor:
    """w2c (..., 4, 4), K (..., 3, 3) pixels -> (..., 9) float32, as DA3's camera encoder input."""
    H, W = hw
    c2w = rigid_inverse(w2c)
    quat = rotmat_to_quat_xyzw(c2w[..., :3, :3])
    fov_h = 2 * torch.atan((H / 2) / K[..., 1, 1])
    fov_w = 2 * torch.atan((W / 2) / K[..., 0, 0])
    return torch.cat([c2w[..., :3, 3], quat, fov_h[..., None], fov_w[..., None]], dim=-1).float()


def decode_pose_encoding(pose_enc: Tensor, hw: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """(B, N, 9) -> (w2c (B, N, 3, 4), K (B, N, 3, 3)) as DA3's camera decoder output."""
    H, W = hw
    R = quat_xyzw_to_rotmat(pose_enc[..., 3:7])
    c2w = torch.cat([R, pose_enc[..., :3, None]], dim=-1)
    fy = (H / 2.0) / torch.clamp(torch.tan(pose_enc[..., 7] / 2.0), 1e-6)
    fx = (W / 2.0) / torch.clamp(torch.tan(pose_enc[..., 8] / 2.0), 1e-6)
    K = torch.zeros(pose_enc.shape[:-1] + (3, 3), dtype=pose_enc.dtype, device=pose_enc.device)
    K[..., 0, 0] = fx
    K[..., 1, 1] = fy
    K[..., 0, 2] = W / 2
    K[..., 1, 2] = H / 2
    K[..., 2, 2] = 1.0
    return rigid_inverse(c2w), K
