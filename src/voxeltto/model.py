"""The assembled VoxelTTO model: a frozen DA3 backbone plus the trainable voxel-aligned head.

``VoxelTTO(cfg).forward(images, cameras=None)`` -> :class:`VoxelTTOOutput`.

Frames (see :mod:`voxeltto.head.normalize`): without cameras the head works in DA3's predicted
frame (reference view 0 = identity, DA3's normalised scale; factor to the output 1). With
cameras it works in the TTO frame of the given cameras (first camera = identity, unit mean
camera-centre distance); the VFM is conditioned on the same cameras after DA3's own median
normalisation and its depth is rescaled into the TTO frame. ``output.normalization`` maps user
units to the head's frame; ``output.gaussians_user()`` reports the scene in user units.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn

from voxeltto.core.cameras import Cameras
from voxeltto.core.config import Config, register_preset
from voxeltto.core.errors import WeightsError
from voxeltto.core.gaussians import Gaussians
from voxeltto.core.geometry import Sim3
from voxeltto.core.state_dict import compare
from voxeltto.head.config import HeadConfig
from voxeltto.head.decoder import DecodedGaussians
from voxeltto.head.head import VoxelHead
from voxeltto.head.lift import masked_depth
from voxeltto.head.normalize import gaussians_to_user, normalize_cameras
from voxeltto.head.voxelize import Voxels
from voxeltto.tto.config import TTOConfig
from voxeltto.tto.loop import align_to_user, prepare_lift
from voxeltto.vfm import DA3Config, DA3Net, VFMOutput
from voxeltto.vfm.checkpoint import read_safetensors, resolve_checkpoint
from voxeltto.vfm.preprocess import imagenet_normalize, normalize_extrinsics

__all__ = ["VoxelTTOConfig", "VoxelTTO", "VoxelTTOOutput"]


@dataclass
class VoxelTTOConfig(Config):
    vfm: DA3Config = field(default_factory=DA3Config)
    """Architecture of the frozen DA3 backbone."""
    head: HeadConfig = field(default_factory=HeadConfig)
    """The trainable voxel-aligned Gaussian head."""
    ref_view_strategy: str = "first"
    """The predicted world frame is input view 0."""
    tto: TTOConfig = field(default_factory=TTOConfig)
    """The preset's TTO defaults (lr, rank, ...)"""
    process_res: int = 504
    """The size the preset runs at: the longest image side, in pixels (a multiple of the patch size);
    larger images are scaled down to it with the aspect kept (voxeltto.pipeline.fit_size)"""


def _vfm(name: str) -> DA3Config:
    # DA3-GIANT's own GS head is not used (the voxel head replaces it): not built
    return DA3Config.preset(name).replace(gs_head=False)


for _name in ("da3-small", "da3-base", "da3-large", "da3-giant"):
    def _factory(n=_name) -> VoxelTTOConfig:
        return VoxelTTOConfig(vfm=_vfm(n), head=HeadConfig.preset(n))

    _factory.__annotations__["return"] = VoxelTTOConfig
    register_preset(_name)(_factory)


@register_preset("tiny")
def _tiny() -> VoxelTTOConfig:
    """For tests: a 4-block 32-wide VFM and the tiny head (voxel size matched to ~32 px images)."""
    vfm = DA3Config(name="vits", embed_dim=32, depth=4, num_heads=2, alt_start=2, qknorm_start=2,
                    rope_start=2, out_layers=[0, 1, 2, 3], head_features=16,
                    head_out_channels=[8, 16, 32, 32], cam_enc_heads=2, cam_enc_depth=1)
    head = HeadConfig.preset("tiny")
    # voxels and Gaussian sizes in pixel footprints (z / f): one voxel per footprint, an untrained
    # Gaussian 0.5 footprint wide, the same at any resolution and in any frame (training, posed,
    # unposed). Measured with true depth into the head at 224 px (procedural room 1234, 8 -> 8 views):
    # 26.6 dB against 21.9 dB for the old fixed 0.02 frame units (docs/demo_weights.md)
    head.voxel.size_unit, head.voxel.voxel_size = "footprint", 1.0
    head.decoder.scale_unit, head.decoder.scale_prior_voxels = "footprint", 0.5
    # a 32-wide network moves little per Adam step at DA3's lr: lr, rank and translation weight
    # from a sweep of the bundled weights' 20-step TTO on unseen rooms (docs/demo_weights.md);
    # A from the first gradient and held fixed (only B fitted): over 50 rooms, 20 steps lower the
    # rotation error >= 3x on 48 (random, trained A at lr 3e-2: 25); 25 steps on all 50.
    # The posed depth is refined photometrically (procedural scenes: constant brightness holds);
    # the free-space filter stays off (mixed over 14 rooms: AbsRel 3 better, 2 worse by > 1 point)
    # Rotation loss: the geodesic angle, not the library default (the paper's chordal form). On 21
    # unseen scenes chordal lowers the translation error 3.05 -> 1.87 and gains 0.18 dB, but the
    # rotation error rises 5.0 -> 5.7 deg and 20 steps no longer cut it 3x (2.4x on the rooms of
    # tests/test_tto_bundled.py): lr and w_t above were tuned for the angle (docs/paper_fidelity.md)
    tto = TTOConfig(lr=4e-2, rank=16, w_t=0.03, lora_init="gradient", train_A=False, depth_refine=True,
                    rot_loss="angle")
    # the VFM was trained at 56x84 (docs/demo_weights.md); its depth at 112 px is within a few
    # AbsRel points of 84 px, and the head (trained at 112 px) gains ~1 dB at 224 px test views
    # over 84 px inputs: 112 px is the longest side the preset runs at
    return VoxelTTOConfig(vfm=vfm, head=head, tto=tto, process_res=112)


@dataclass
class VoxelTTOOutput:
    """One scene's prediction.

    vfm: the backbone's predictions (batch of 1); cameras: the N cameras in the head's frame;
    depth: (N, H, W) the depth that was lifted (head's frame); normalization: Sim3 user -> head
    frame; voxels; gaussians: (V n) Gaussians in the head's frame; voxel / child: (V n,) the
    parent voxel and child index of every Gaussian; pixel_feats: (N, C_f, H, W).
    """

    vfm: VFMOutput
    cameras: Cameras
    depth: Tensor
    normalization: Sim3
    voxels: Voxels
    gaussians: Gaussians
    voxel: Tensor
    child: Tensor
    pixel_feats: Tensor

    def gaussians_user(self) -> Gaussians:
        """The Gaussians in the user's units and frame."""
        return gaussians_to_user(self.gaussians, self.normalization)

    def cameras_user(self) -> Cameras:
        inv = self.normalization.inverse()
        c = self.cameras
        return Cameras(inv.apply_w2c(c.w2c), c.K, c.height, c.width)

    @property
    def decoded(self) -> DecodedGaussians:
        return DecodedGaussians(self.gaussians, self.voxel, self.child)


class VoxelTTO(nn.Module):
    """Frozen DA3 (``vfm``) + trainable :class:`VoxelHead` (``head``)."""

    def __init__(self, cfg: VoxelTTOConfig) -> None:
        super().__init__()
        if cfg.head.dpt.dim_in != 2 * cfg.vfm.embed_dim:
            raise ValueError(f"head.dpt.dim_in ({cfg.head.dpt.dim_in}) must be 2 x the VFM width "
                             f"({2 * cfg.vfm.embed_dim})")
        if cfg.head.dpt.patch_size != cfg.vfm.patch_size:
            raise ValueError("head.dpt.patch_size must equal the VFM patch size")
        if cfg.process_res < 2 * cfg.vfm.patch_size or cfg.process_res % cfg.vfm.patch_size:
            raise ValueError(f"process_res ({cfg.process_res}) must be a multiple of the patch size "
                             f"({cfg.vfm.patch_size}), at least 2 patches")
        self.cfg = cfg
        self.vfm = DA3Net(cfg.vfm)
        self.head = VoxelHead(cfg.head)
        self.vfm.requires_grad_(False)
        self.vfm.eval()

    @classmethod
    def from_preset(cls, name: str) -> VoxelTTO:
        return cls(VoxelTTOConfig.preset(name))

    def load_vfm(self, source: str | Path) -> None:
        """Load DA3 weights (file, folder or hub id) into the frozen VFM, strictly.

        DA3-GIANT checkpoints carry DA3's own GS head, which VoxelTTO replaces and does not build:
        those ``gs_head.*`` tensors are skipped; any other mismatch raises.
        """

        weights, _ = resolve_checkpoint(source)
        sd = read_safetensors(weights)
        own = self.vfm.state_dict()
        if not any(k.startswith("gs_head.") for k in own):
            sd = {k: v for k, v in sd.items() if not k.startswith("gs_head.")}
        report = compare(sd, own)
        if not report.ok:
            raise WeightsError(f"{weights} does not match the VFM: {report}")
        self.vfm.load_state_dict(sd)
        self.vfm.requires_grad_(False)

    def train(self, mode: bool = True) -> VoxelTTO:
        super().train(mode)
        self.vfm.eval()  # frozen: no dropout / stochastic depth, whatever the head does
        return self

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def run_vfm(self, images: Tensor, cameras: Cameras | None = None
                ) -> tuple[VFMOutput, Cameras, Tensor, Sim3]:
        """images (N, 3, H, W) in [0, 1] -> (VFM output, cameras, depth (N, H, W), user->head Sim3)."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (N, 3, H, W) in [0, 1], got {tuple(images.shape)}")
        n, _, H, W = images.shape
        x = imagenet_normalize(images)[None]
        # gradients only flow into the VFM when something in it trains (LoRA during TTO)
        grad = torch.is_grad_enabled() and any(p.requires_grad for p in self.vfm.parameters())
        with torch.set_grad_enabled(grad):
            if cameras is None:
                out = self.vfm(x, ref_view_strategy=self.cfg.ref_view_strategy)
                cams = out.cameras(0)
                sim = Sim3.identity(cams.dtype, cams.device)
                depth = out.depth[0]
            else:
                if len(cameras) != n or (cameras.height, cameras.width) != (H, W):
                    raise ValueError(f"cameras ({len(cameras)} of {cameras.height}x{cameras.width}) do not "
                                     f"match images {n}x{H}x{W}")
                cams, sim = normalize_cameras(cameras.to(device=images.device, dtype=torch.float32))
                w2c_da3, med = normalize_extrinsics(cams.w2c[None])
                out = self.vfm(x, w2c_da3, cams.K[None], ref_view_strategy=self.cfg.ref_view_strategy)
                depth = out.depth[0] * med  # DA3's median-normalised units -> the TTO frame
        return out, cams, depth, sim

    def forward(self, images: Tensor, cameras: Cameras | None = None, *,
                vfm_input: str = "cameras", lift_mask: Tensor | None = None) -> VoxelTTOOutput:
        """images (N, 3, H, W) in [0, 1], H and W multiples of 14; cameras: optional N user cameras.

        vfm_input (with cameras): ``"cameras"`` conditions the VFM on them (DA3's posed mode);
        ``"unposed"`` runs it without them, as the posed inference path does before TTO: its
        depth is brought into the cameras' frame (trajectory alignment, then the depth scale
        fitted to the given cameras, ``self.cfg.tto``) and lifted with the given cameras.
        lift_mask: (N, H, W) bool, the pixels to lift (the others are left out, as pixels without
        a valid depth).
        """
        if cameras is not None and vfm_input == "unposed":
            out, cams, depth, sim = self._run_vfm_unposed_lift(images, cameras)
        elif vfm_input in ("cameras", "unposed"):
            out, cams, depth, sim = self.run_vfm(images, cameras)
        else:
            raise ValueError(f"vfm_input must be 'cameras' or 'unposed', got {vfm_input!r}")
        feats = [p[0] for p, _ in out.feats]
        if lift_mask is not None:
            depth = masked_depth(depth, lift_mask)
        h = self.head(feats, images, depth, out.depth_conf[0], cams,
                      user_scale=None if cameras is None else float(sim.s))
        d = h.decoded
        return VoxelTTOOutput(out, cams, depth, sim, h.voxels, d.gaussians, d.voxel, d.child, h.pixel_feats)

    def _run_vfm_unposed_lift(self, images: Tensor, cameras: Cameras
                              ) -> tuple[VFMOutput, Cameras, Tensor, Sim3]:

        n = images.shape[0]
        if len(cameras) != n or (cameras.height, cameras.width) != tuple(images.shape[-2:]):
            raise ValueError(f"cameras ({len(cameras)} of {cameras.height}x{cameras.width}) do not "
                             f"match images {n}x{images.shape[-2]}x{images.shape[-1]}")
        cameras = cameras.to(device=images.device, dtype=torch.float32)
        with torch.no_grad():
            out = self.vfm(imagenet_normalize(images)[None], ref_view_strategy=self.cfg.ref_view_strategy)
            res = prepare_lift(align_to_user(out, list(range(n)), cameras), images, cameras, self.cfg.tto)
        cams_h, depth_h = res.head_inputs()
        return out, cams_h, depth_h, res.user_to_head
