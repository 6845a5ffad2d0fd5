"""VFM mode: train a *reduced* DA3-architecture VFM from scratch on procedural clips.

This is not the paper's recipe (the paper never trains the VFM; it uses the released DA3
weights). It exists because no pretrained weights can be downloaded here: the demo weights are a
tiny DA3-architecture network trained with this mode. Small presets only (``tiny``, the VFM of the
tiny VoxelTTO preset; ``da3-small``). Run it with ``voxeltto train configs/vfm-tiny.yaml``; the
checkpoint's ``weights.safetensors`` holds the DA3Net state dict, loadable as
``model.vfm_weights`` for head training.

The network predicts, without cameras, depth and cameras in its own frame (view 0 = identity,
arbitrary scale). Ground truth is brought to the same convention with
:func:`voxeltto.core.geometry.normalize_to_first_camera`, and the remaining scale is fitted per
clip (``s = median(D_gt / D)``, no gradient) and applied to predicted depth, translations and ray
origins alike. Losses (weights ``vfm_loss.*``):

* ``depth``: mean |log(s D) - log D_gt| over valid ground truth;
* ``depth_grad``: L1 of the x/y finite differences of log depth (sharp, correctly placed edges);
* ``camera``: L1 on the DA3 pose encoding (c2w translation, xyzw quaternion with its sign
  matched, two fields of view) against :meth:`Cameras.to_da3_pose_encoding` of the ground truth;
* ``ray``: L1 between predicted unit ray directions and origins (scaled by s) and the ground-truth
  rays at the ray map's resolution.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from voxeltto.core.cameras import Cameras
from voxeltto.core.errors import InputError
from voxeltto.core.geometry import normalize_to_first_camera
from voxeltto.data.views import Views
from voxeltto.model import VoxelTTOConfig
from voxeltto.vfm import DA3Config, DA3Net
from voxeltto.vfm.preprocess import imagenet_normalize

from .config import ConfigError, ModelSpec, VFMLossConfig

__all__ = ["VFMTask", "vfm_losses", "SMALL_VFM_PRESETS"]

SMALL_VFM_PRESETS = ("tiny", "da3-small")


def _vfm_config(name: str):

    if name not in SMALL_VFM_PRESETS:
        raise ConfigError(f"VFM mode trains small presets only {SMALL_VFM_PRESETS}, got {name!r}; the paper "
                          f"recipe uses released DA3 weights (model.vfm_weights) and never trains the VFM")
    if name == "tiny":
        return VoxelTTOConfig.preset("tiny").vfm
    return DA3Config.preset(name).replace(gs_head=False)


def _valid(d: Tensor) -> Tensor:
    return torch.isfinite(d) & (d > 0)


def vfm_losses(out, views: Views, cfg: VFMLossConfig, scale: Tensor | None = None
               ) -> tuple[Tensor, dict[str, Tensor]]:
    """The four VFM losses of one clip (batch of 1); ``out`` is a :class:`voxeltto.vfm.VFMOutput`.

    scale: the factor from the network's units to the first-camera frame when it was given the
    true cameras (DA3's median distance); None fits it per clip from the depth.
    """
    if views.depths is None:
        raise InputError("VFM mode needs ground-truth depth in every clip")
    w2c_n, sim = normalize_to_first_camera(views.cameras.w2c.double())
    s_gt = sim.s.to(views.depths)
    gt_cams = Cameras(w2c_n.float(), views.cameras.K, views.height, views.width)
    gt_d = views.depths * s_gt
    pred_d = out.depth[0].float()
    m = _valid(gt_d) & _valid(pred_d)
    if not bool(m.any()):
        raise InputError("clip has no valid depth pixels")
    if scale is not None:  # conditioned on the true cameras: the scale is fixed by them
        s = scale.to(pred_d).detach()
    else:
        with torch.no_grad():
            s = (gt_d[m] / pred_d[m]).median()
    log_p = torch.log(torch.where(m, pred_d * s, torch.ones_like(pred_d)))
    log_g = torch.log(torch.where(m, gt_d, torch.ones_like(gt_d)))
    parts: dict[str, Tensor] = {}
    parts["depth"] = ((log_p - log_g).abs() * m).sum() / m.sum()
    gx = m[..., 1:] & m[..., :-1]
    gy = m[..., 1:, :] & m[..., :-1, :]
    dx = (log_p.diff(dim=-1) - log_g.diff(dim=-1)).abs()
    dy = (log_p.diff(dim=-2) - log_g.diff(dim=-2)).abs()
    parts["depth_grad"] = 0.5 * ((dx * gx).sum() / gx.sum().clamp_min(1)
                                 + (dy * gy).sum() / gy.sum().clamp_min(1))
    pe_gt = gt_cams.to_da3_pose_encoding()
    pe = out.pose_enc[0].float()
    q, q_gt = F.normalize(pe[:, 3:7], dim=-1), pe_gt[:, 3:7]
    sign = torch.where((q * q_gt).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    parts["camera"] = ((pe[:, :3] * s - pe_gt[:, :3]).abs().mean() + (q * sign - q_gt).abs().mean()
                       + (pe[:, 7:] - pe_gt[:, 7:]).abs().mean())
    ray = out.ray[0].float()  # (N, rh, rw, 6): direction, origin
    rh, rw = ray.shape[1:3]
    o_gt, d_gt = gt_cams.resize(rh, rw).rays()
    parts["ray"] = ((F.normalize(ray[..., :3], dim=-1) - d_gt).abs().mean()
                    + (ray[..., 3:] * s - o_gt).abs().mean())
    total = (cfg.depth * parts["depth"] + cfg.depth_grad * parts["depth_grad"] + cfg.camera * parts["camera"]
             + cfg.ray * parts["ray"])
    return total, {k: v.detach() for k, v in parts.items()}


class VFMTask(nn.Module):
    """``forward(views) -> (loss, parts)``; ``trainable`` is the whole DA3Net."""

    find_unused_parameters = True  # e.g. the camera encoder, unused when no cameras are given

    def __init__(self, vfm: nn.Module, loss: VFMLossConfig):
        super().__init__()
        self.vfm = vfm
        self.loss_cfg = loss

    @property
    def trainable(self) -> nn.Module:
        return self.vfm

    @classmethod
    def from_spec(cls, spec: ModelSpec, loss: VFMLossConfig) -> VFMTask:

        cfg = _vfm_config(spec.preset)
        if spec.overrides:  # e.g. ["embed_dim=64", "num_heads=4"]: a resized VFM of the same design
            try:
                cfg = cfg.override(list(spec.overrides))
            except Exception as e:
                raise ConfigError(f"model.overrides: {e}") from None
        return cls(DA3Net(cfg), loss)

    def set_grad_checkpointing(self, on: bool) -> None:
        self.vfm.set_gradient_checkpointing(on)

    def forward(self, views: Views) -> tuple[Tensor, dict[str, Tensor]]:

        ps = self.vfm.cfg.patch_size if hasattr(self.vfm, "cfg") else 14
        if views.height % ps or views.width % ps:
            raise InputError(f"VFM mode needs image sizes that are multiples of {ps}, got "
                             f"{views.height}x{views.width}")
        x = imagenet_normalize(views.images)[None]
        # a share of clips sees the true cameras so the camera encoder (posed runs, TTO) is trained
        # too; the draw uses the clip's own seeded RNG, so runs stay reproducible
        if self.loss_cfg.cond_prob > 0 and float(torch.rand(())) < self.loss_cfg.cond_prob:
            from voxeltto.vfm.preprocess import normalize_extrinsics

            w2c_n, _ = normalize_to_first_camera(views.cameras.w2c.double())
            w2c_da3, med = normalize_extrinsics(w2c_n.float()[None])
            out = self.vfm(x, w2c_da3, views.cameras.K.float()[None], ref_view_strategy="first")
            return vfm_losses(out, views, self.loss_cfg, scale=med)
        out = self.vfm(x, ref_view_strategy="first")
        return vfm_losses(out, views, self.loss_cfg)
