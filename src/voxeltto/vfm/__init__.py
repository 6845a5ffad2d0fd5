"""DA3-compatible visual foundation model (frozen backbone) with LoRA adapters for TTO.

Building blocks of the DPT (for VoxelTTO's feature DPT) live in :mod:`voxeltto.vfm.dpt_blocks`.
"""

from .config import HUB_IDS, DA3Config
from .dpt_blocks import (
           FusionBlock,
           ResidualConvUnit,
           make_projections,
           make_resizers,
           make_scratch,
           uv_pos_embed,
)
from .net import DA3Net, VFMOutput

__all__ = ["DA3Config", "DA3Net", "VFMOutput", "HUB_IDS", "FusionBlock", "ResidualConvUnit",
           "make_projections", "make_resizers", "make_scratch", "uv_pos_embed"]
