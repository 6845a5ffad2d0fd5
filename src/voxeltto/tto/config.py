"""TTO settings (documented defaults)."""

from __future__ import annotations

from dataclasses import dataclass

from voxeltto.core.config import Config, register_preset

__all__ = ["TTOConfig"]


@dataclass
class TTOConfig(Config):
    """L_TTO = lambda_pose (L_rot + w_t L_trans) + lambda_K L_K (see :mod:`voxeltto.tto.losses`)."""

    steps: int = 20  # Adam steps on the adapters (the paper's budget)
    lr: float = 1e-3  # Adam learning rate of the adapters
    rank: int = 8  # LoRA rank
    alpha: float | None = None  # LoRA scale alpha / rank (None: 1)
    blocks: list[int] | None = None  # adapted blocks (None: every block from alt_start)
    lambda_pose: float = 1.0
    w_t: float = 1.0  # translation weight inside the pose term
    lambda_K: float = 0.1  # intrinsics term (0 disables it)
    beta_t: float = 0.1  # SmoothL1 transition of the (unit-mean-distance) translations
    beta_K: float = 0.01  # SmoothL1 transition of the image-size-normalised intrinsics
    early_stop_loss: float = 0.0  # stop once the loss is below this (0: never)
    early_stop_patience: int = 0  # stop after this many steps without a 1% improvement (0: never)
    ref_view_strategy: str = "first"  # predicted world = input view 0
    seed: int = 0  # LoRA A initialisation
    progress: bool = True  # tqdm bar with the per-step log


@register_preset("default")
def _default() -> TTOConfig:
    return TTOConfig()


@register_preset("test")
def _test() -> TTOConfig:
    """Tiny random models in tests: more steps, larger steps."""
    return TTOConfig(steps=50, lr=1e-2, progress=False)
