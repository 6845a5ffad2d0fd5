"""Training: the head with the VFM frozen (paper recipe), and a separate small VFM-from-scratch mode.

    from voxeltto.train import TrainConfig, train
    result = train(TrainConfig.preset("tiny-head").override(["run.out_dir=runs/t"]))

Command line: ``voxeltto train CONFIG [key=value ...]``; multi-GPU via ``torchrun`` (see
:mod:`voxeltto.core.distributed` and ``docs/training.md``).
"""

from .checkpoint import CheckpointError, latest_checkpoint, load_checkpoint, save_checkpoint
from .config import DataConfig, DatasetSpec, LossConfig, ModelSpec, OptimConfig, RunConfig, TrainConfig
from .loop import Trainer, TrainResult, build_task, preflight, train
from .losses import TrainPrediction, align_depth, head_loss, masked_l1
from .schedule import WarmupCosine, build_optimizer, warmup_cosine_lr

__all__ = [
    "CheckpointError", "DataConfig", "DatasetSpec", "LossConfig", "ModelSpec", "OptimConfig", "RunConfig",
    "TrainConfig", "TrainPrediction", "TrainResult", "Trainer", "WarmupCosine", "align_depth",
    "build_optimizer", "build_task", "head_loss", "latest_checkpoint", "load_checkpoint", "masked_l1",
    "preflight",
    "save_checkpoint", "train", "warmup_cosine_lr",
]
