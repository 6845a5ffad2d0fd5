"""TTO losses on the aligned cameras (see :mod:`voxeltto.tto.align`).

* L_rot, rotations relative to the first camera: by default (``rot_loss="chordal"``)
  1/(2M) sum_i [3 - tr(R_pred,i^T R_gt,i)] (= mean of 1 - cos(angle_i) = 1/(4M) sum
  ||R_pred,i - R_gt,i||_F^2), whose gradient fades near agreement: exactly the paper's rotation
  loss; ``"angle"``: the mean geodesic angle in radians (opt-in; worse translation in the toggle
  ablation, docs/paper_fidelity.md);
* L_trans = SmoothL1(c_pred, c_gt; beta_t), mean over views and axes, on the first-camera-frame,
  unit-mean-distance camera centres (``trans_target="centres"``, the default) or on the w2c
  translations t_i = -R_i c_i of the same normalised cameras (``"translations"``; |t_i| = |c_i|
  in that frame, so dividing each set by its own mean translation norm is the same scale);
* L_K = SmoothL1 on (fx / W, fy / H, cx / W, cy / H) (intrinsics normalised by the image size so
  the term does not depend on the resolution; beta_K), mean over views and the four values;
  ``intrinsics_units="pixels"``: on the raw (fx, fy, cx, cy) in pixels;
* L_TTO = lambda_pose (L_rot + w_t L_trans) + lambda_K L_K.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .align import first_camera_frame
from .config import TTOConfig

__all__ = ["rotation_loss", "rotation_angle_loss", "translation_loss", "camera_translations",
           "intrinsics_loss", "tto_loss"]


def rotation_loss(R_pred: Tensor, R_gt: Tensor) -> Tensor:
    """(M, 3, 3) x 2 -> () 1/(2M) sum [3 - tr(R_pred^T R_gt)]."""
    tr = (R_pred * R_gt).sum(dim=(-1, -2))  # tr(A^T B) = sum A * B
    return (3.0 - tr).sum() / (2 * R_pred.shape[0])


def rotation_angle_loss(R_pred: Tensor, R_gt: Tensor, eps: float = 1e-30) -> Tensor:
    """(M, 3, 3) x 2 -> () mean geodesic angle (radians) of R_pred^T R_gt.

    atan2(|axis| sin, cos) from the skew and trace parts stays accurate at small and large angles;
    ``eps`` under the square root keeps the gradient finite at exact agreement. Unlike the
    chordal 1 - cos(theta), its gradient does not vanish as theta -> 0, which matters with a
    20-step budget.
    """
    Rr = R_pred.transpose(-1, -2) @ R_gt
    v = torch.stack([Rr[..., 2, 1] - Rr[..., 1, 2], Rr[..., 0, 2] - Rr[..., 2, 0],
                     Rr[..., 1, 0] - Rr[..., 0, 1]], dim=-1)
    sin = 0.5 * torch.sqrt((v * v).sum(-1) + eps)
    cos = 0.5 * (Rr.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0)
    return torch.atan2(sin, cos).mean()


def translation_loss(c_pred: Tensor, c_gt: Tensor, beta: float = 0.1) -> Tensor:
    return F.smooth_l1_loss(c_pred, c_gt, beta=beta)


def camera_translations(R: Tensor, c: Tensor) -> Tensor:
    """w2c translations t_i = -R_i c_i (M, 3) of cameras with rotations R (M, 3, 3) and centres c (M, 3)."""
    return -(R @ c[..., None])[..., 0]


def _k_vec(K: Tensor, hw: tuple[int, int], units: str = "normalised") -> Tensor:
    if units == "pixels":
        return torch.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], dim=-1)
    if units != "normalised":
        raise ValueError(f"intrinsics units must be 'normalised' or 'pixels', got {units!r}")
    H, W = hw
    return torch.stack([K[:, 0, 0] / W, K[:, 1, 1] / H, K[:, 0, 2] / W, K[:, 1, 2] / H], dim=-1)


def intrinsics_loss(K_pred: Tensor, K_gt: Tensor, hw: tuple[int, int], beta: float = 0.01,
                    units: str = "normalised") -> Tensor:
    """SmoothL1 over views and (fx, fy, cx, cy), divided by (W, H, W, H) for ``units="normalised"``,
    raw pixels for ``"pixels"``."""
    return F.smooth_l1_loss(_k_vec(K_pred, hw, units), _k_vec(K_gt.to(K_pred), hw, units), beta=beta)


def tto_loss(pred_w2c: Tensor, pred_K: Tensor, gt_w2c: Tensor, gt_K: Tensor | None, hw: tuple[int, int],
             cfg=None) -> tuple[Tensor, dict[str, float]]:
    """pred_w2c (M, 3|4, 4), pred_K (M, 3, 3), gt_w2c (M, 4, 4), gt_K (M, 3, 3) or None.

    Returns (L_TTO, {"loss", "rot", "trans", "K"} as floats). ``cfg``: a TTOConfig (defaults if None).
    """

    cfg = cfg or TTOConfig()
    if pred_w2c.shape[0] != gt_w2c.shape[0]:
        raise ValueError(f"{pred_w2c.shape[0]} predicted cameras but {gt_w2c.shape[0]} given")
    if pred_w2c.shape[0] < 2:
        raise ValueError("the TTO loss needs at least 2 cameras (1 has no relative pose)")
    Rp, cp, _ = first_camera_frame(pred_w2c)
    Rg, cg, _ = first_camera_frame(gt_w2c.to(pred_w2c))
    l_rot = rotation_angle_loss(Rp, Rg) if cfg.rot_loss == "angle" else rotation_loss(Rp, Rg)
    if cfg.trans_target == "translations":
        l_t = translation_loss(camera_translations(Rp, cp), camera_translations(Rg, cg), cfg.beta_t)
    else:
        l_t = translation_loss(cp, cg, cfg.beta_t)
    loss = cfg.lambda_pose * (l_rot + cfg.w_t * l_t)
    l_k = torch.zeros((), dtype=loss.dtype, device=loss.device)
    if gt_K is not None and cfg.lambda_K > 0:
        l_k = intrinsics_loss(pred_K, gt_K, hw, cfg.beta_K, cfg.intrinsics_units)
        loss = loss + cfg.lambda_K * l_k
    parts = {"loss": float(loss.detach()), "rot": float(l_rot.detach()), "trans": float(l_t.detach()),
             "K": float(l_k.detach())}
    return loss, parts
