"""DA3-compatible visual foundation model (frozen backbone) with LoRA adapters for TTO.

    net = load_da3("checkpoints/da3-base")          # or DA3Net(DA3Config.preset("da3-base"))
    out = net(images)                               # (B, N, 3, H, W) ImageNet-normalised
    out.depth, out.cameras(0), out.feats            # feats: 4 x (patch (B,N,P,2C), cam (B,N,2C))

Building blocks of the DPT (for VoxelTTO's feature DPT) live in :mod:`voxeltto.vfm.dpt_blocks`;
LoRA in :mod:`voxeltto.vfm.lora`; inputs in :mod:`voxeltto.vfm.preprocess`.
"""

from .checkpoint import load_da3, load_state_dict_file
from .config import HUB_IDS, DA3Config
from .net import DA3Net, VFMOutput

__all__ = [
    "DA3Config", "DA3Net", "VFMOutput", "HUB_IDS", "load_da3", "load_state_dict_file",
]
