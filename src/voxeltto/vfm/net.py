"""DA3Net: the DA3 any-view network (``DepthAnything3Net``) with identical state-dict keys.

    net = DA3Net(DA3Config.preset("da3-small"))
    out = net(images)                      # images (B, N, 3, H, W), ImageNet-normalised
    out.depth, out.extrinsics, out.cameras(0)

Precision: float32 on the CPU; on CUDA the backbone runs under bf16 autocast (heads, camera
encoder/decoder in float32), as DA3 does on bf16-capable GPUs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from voxeltto.core.cameras import Cameras

from .cam_dec import CameraDecoder
from .cam_enc import CameraEncoder
from .config import DA3Config
from .dualdpt import DualDPT
from .gs_head import GSHeadWeights
from .pose_encoding import decode_pose_encoding
from .ref_view import STRATEGIES
from .vit import Backbone, ViTState

__all__ = ["DA3Net", "VFMOutput"]


@dataclass
class VFMOutput:
    """DA3 predictions. B batches of N views at H x W; h x w patch grid; C = embed_dim.

    depth, depth_conf: (B, N, H, W); extrinsics: (B, N, 3, 4) world-to-camera (world = the
    reference view's camera, unit scale arbitrary but shared with depth); intrinsics: (B, N, 3, 3)
    pixels; pose_enc: (B, N, 9) raw decoder output; ray: (B, N, 8h, 8w, 6) (direction,
    origin) and ray_conf: (B, N, 8h, 8w); feats: the four out layers as (patch (B, N, h*w, 2C),
    camera token (B, N, 2C)); patch_hw: (h, w).
    """

    depth: Tensor
    depth_conf: Tensor
    extrinsics: Tensor
    intrinsics: Tensor
    pose_enc: Tensor
    ray: Tensor
    ray_conf: Tensor
    feats: list[tuple[Tensor, Tensor]]
    patch_hw: tuple[int, int]

    @property
    def image_hw(self) -> tuple[int, int]:
        return tuple(self.depth.shape[-2:])

    def cameras(self, b: int = 0) -> Cameras:
        """The predicted cameras of batch item ``b`` as :class:`~voxeltto.core.Cameras`."""
        e = self.extrinsics[b].float()
        w2c = torch.zeros(e.shape[0], 4, 4, dtype=e.dtype, device=e.device)
        w2c[:, :3] = e
        w2c[:, 3, 3] = 1.0
        H, W = self.image_hw
        return Cameras(w2c, self.intrinsics[b].float(), H, W)


class DA3Net(nn.Module):
    """Backbone (``backbone.pretrained``), ``head`` (DualDPT), ``cam_enc``, ``cam_dec``."""

    def __init__(self, cfg: DA3Config) -> None:
        super().__init__()
        self.cfg = cfg
        C = cfg.embed_dim
        self.backbone = Backbone(cfg)
        self.head = DualDPT(2 * C, cfg.head_features, list(cfg.head_out_channels), cfg.patch_size)
        self.cam_dec = CameraDecoder(2 * C)
        self.cam_enc = CameraEncoder(C, cfg.cam_enc_heads, cfg.cam_enc_depth)
        if cfg.gs_head:
            self.gs_head = GSHeadWeights(2 * C, cfg.head_features, list(cfg.head_out_channels))
        self.autocast_cuda = True  # bf16 backbone on CUDA

    @property
    def vit(self):
        return self.backbone.pretrained

    # -- input checks ------------------------------------------------------------------------------
    def _check(self, images: Tensor, extrinsics, intrinsics, strategy: str) -> None:
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, N, 3, H, W), got {tuple(images.shape)}")
        H, W = images.shape[-2:]
        p = self.cfg.patch_size
        if H % p or W % p:
            raise ValueError(f"image size {H}x{W} must be a multiple of {p} (see vfm.preprocess)")
        if strategy not in STRATEGIES:
            raise ValueError(f"unknown ref_view_strategy {strategy!r}; use one of {STRATEGIES}")
        if (extrinsics is None) != (intrinsics is None):
            raise ValueError("give both extrinsics and intrinsics for camera conditioning, or neither")
        if extrinsics is not None:
            B, N = images.shape[:2]
            if tuple(extrinsics.shape) != (B, N, 4, 4) or tuple(intrinsics.shape) != (B, N, 3, 3):
                raise ValueError(f"extrinsics must be (B, N, 4, 4) and intrinsics (B, N, 3, 3) for "
                                 f"images {tuple(images.shape)}, got {tuple(extrinsics.shape)} and "
                                 f"{tuple(intrinsics.shape)}")

    def _autocast(self, device: torch.device):
        enabled = device.type == "cuda" and self.autocast_cuda
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=enabled)

    # -- split forward (prefix caching for TTO) ----------------------------------------------------------
    def begin(self, images: Tensor, extrinsics: Tensor | None = None, intrinsics: Tensor | None = None,
              ref_view_strategy: str = "saddle_balanced") -> ViTState:
        """Embed the images (and encode cameras) -> state before block 0."""
        self._check(images, extrinsics, intrinsics, ref_view_strategy)
        cam_token = None
        if extrinsics is not None:
            with torch.autocast(device_type=images.device.type, enabled=False):
                cam_token = self.cam_enc(extrinsics, intrinsics, tuple(images.shape[-2:]))
        with self._autocast(images.device):
            return self.vit.start(images, cam_token, ref_view_strategy)

    def run_blocks(self, state: ViTState, stop: int | None = None) -> ViTState:
        dev = state.x.device
        with self._autocast(dev):
            return self.vit.run_blocks(state, stop)

    def finish(self, state: ViTState) -> VFMOutput:
        """Remaining blocks, then heads and camera decoding."""
        if state.next_block < self.cfg.depth:
            state = self.run_blocks(state)
        with self._autocast(state.x.device):
            feats = self.vit.collect(state)
        H, W = state.image_hw
        with torch.autocast(device_type=state.x.device.type, enabled=False):
            feats = [(p.float(), c.float()) for p, c in feats]
            heads = self.head([p for p, _ in feats], H, W, chunk=self.cfg.dpt_chunk)
            pose_enc = self.cam_dec(feats[-1][1])
            w2c, K = decode_pose_encoding(pose_enc, (H, W))
        return VFMOutput(heads["depth"], heads["depth_conf"], w2c, K, pose_enc, heads["ray"],
                         heads["ray_conf"], feats, state.patch_hw)

    def predict_pose(self, state: ViTState) -> tuple[Tensor, Tensor, Tensor]:
        """Only the camera branch: remaining blocks + camera decoder, no DPT head (TTO steps).

        -> (pose_enc (B, N, 9), extrinsics (B, N, 3, 4) w2c, intrinsics (B, N, 3, 3)).
        """
        if state.next_block < self.cfg.depth:
            state = self.run_blocks(state)
        last = self.cfg.out_layers[-1]
        if last not in state.outputs:
            raise ValueError(f"out layer {last} was not computed")
        cam = state.outputs[last][:, :, 0]
        with torch.autocast(device_type=state.x.device.type, enabled=False):
            pose_enc = self.cam_dec(cam.float())
            w2c, K = decode_pose_encoding(pose_enc, state.image_hw)
        return pose_enc, w2c, K

    def forward(self, images: Tensor, extrinsics: Tensor | None = None, intrinsics: Tensor | None = None,
                ref_view_strategy: str = "saddle_balanced") -> VFMOutput:
        """images (B, N, 3, H, W) ImageNet-normalised; optional cameras (B, N, 4, 4) w2c and
        (B, N, 3, 3) pixel intrinsics of the processed images (normalise them first with
        :func:`voxeltto.vfm.preprocess.normalize_extrinsics`, as DA3's API does)."""
        state = self.begin(images, extrinsics, intrinsics, ref_view_strategy)
        return self.finish(state)

    def set_gradient_checkpointing(self, on: bool = True) -> None:
        self.vit.gradient_checkpointing = on
