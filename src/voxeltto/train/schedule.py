"""Optimizer and learning-rate schedule: Adam with linear warm-up then cosine annealing.

lr(step) for step = 0, 1, ... (the lr used by the optimizer step number ``step``):

* warm-up, step < W: ``lr * (step + 1) / W``  (never 0, so the first step already moves);
* then cosine from ``lr`` down to ``min_lr``, reached at ``step = total - 1`` and held after.
"""

from __future__ import annotations

import math

import torch
from torch.optim.lr_scheduler import LRScheduler

from .config import OptimConfig

__all__ = ["warmup_cosine_lr", "WarmupCosine", "build_optimizer"]


def warmup_cosine_lr(step: int, *, lr: float, min_lr: float, warmup_steps: int, total_steps: int) -> float:
    """The learning rate of optimizer step ``step`` (0-based); see the module docstring."""
    if step < warmup_steps:
        return lr * (step + 1) / warmup_steps
    span = max(total_steps - 1 - warmup_steps, 1)
    t = min(max(step - warmup_steps, 0) / span, 1.0)
    return min_lr + 0.5 * (lr - min_lr) * (1.0 + math.cos(math.pi * t))


class WarmupCosine(LRScheduler):
    """:func:`warmup_cosine_lr` as a torch scheduler (its state_dict holds only numbers).

    The peak lr of each param group is its ``initial_lr``; ``min_lr`` scales with it so groups with
    a different peak (e.g. a lower backbone lr) keep their ratio.
    """

    def __init__(self, optimizer: torch.optim.Optimizer, *, warmup_steps: int, total_steps: int,
                 min_lr_ratio: float, last_epoch: int = -1):
        self.warmup_steps = int(warmup_steps)
        self.total_steps = int(total_steps)
        self.min_lr_ratio = float(min_lr_ratio)
        super().__init__(optimizer, last_epoch)

    def get_lr(self) -> list[float]:
        step = self.last_epoch
        return [warmup_cosine_lr(step, lr=base, min_lr=base * self.min_lr_ratio,
                                 warmup_steps=self.warmup_steps, total_steps=self.total_steps)
                for base in self.base_lrs]


def build_optimizer(params, cfg: OptimConfig) -> tuple[torch.optim.Optimizer, WarmupCosine]:
    """Adam (AdamW when ``weight_decay`` > 0, decoupled as usual) plus its :class:`WarmupCosine`."""
    params = [p for p in params if p.requires_grad]
    if not params:
        raise ValueError("the model has no trainable parameters")
    kw = dict(lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps)
    if cfg.weight_decay > 0:
        opt: torch.optim.Optimizer = torch.optim.AdamW(params, weight_decay=cfg.weight_decay, **kw)
    else:
        opt = torch.optim.Adam(params, **kw)
    sched = WarmupCosine(opt, warmup_steps=cfg.warmup_steps, total_steps=cfg.steps,
                         min_lr_ratio=cfg.min_lr / cfg.lr)
    return opt, sched
