"""Dataset readers (one class per dataset) and writers of small copies in each on-disk layout."""

from .arkitscenes import ARKitScenes, write_arkitscenes_copy
from .base import DATASETS, SceneDataset, get_dataset, register_dataset
from .dl3dv import DL3DV, write_dl3dv_copy
from .dtu import DTU, DTUEvaluation, decompose_projection, write_dtu_copy, write_dtu_eval_copy
from .infinigen import Infinigen, write_infinigen_copy
from .replica import Replica, write_replica_copy
from .scannetpp import ScanNetPP, write_scannetpp_copy
from .tanks_temples import TanksAndTemples, write_tanks_temples_copy

__all__ = [
    "ARKitScenes",
    "DATASETS",
    "DL3DV",
    "DTU",
    "DTUEvaluation",
    "Infinigen",
    "Replica",
    "ScanNetPP",
    "SceneDataset",
    "TanksAndTemples",
    "decompose_projection",
    "get_dataset",
    "register_dataset",
    "write_arkitscenes_copy",
    "write_dl3dv_copy",
    "write_dtu_copy",
    "write_dtu_eval_copy",
    "write_infinigen_copy",
    "write_replica_copy",
    "write_scannetpp_copy",
    "write_tanks_temples_copy",
]
