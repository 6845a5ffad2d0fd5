"""The TTO's Adam: torch's Adam update for a handful of adapter tensors, without torch.optim.

Why not ``torch.optim.Adam``: in torch 2.x every optimizer's constructor and step are wrapped in
``torch._disable_dynamo``, which imports the whole ``torch._dynamo`` compiler stack on first use
(about 2 s on a 2-core CPU). TTO runs once per ``voxeltto reconstruct`` / ``demo`` process and
takes ~0.3 s itself at the demo's size, so that import was the largest single cost of the posed
run. The update here is torch's single-tensor Adam (``torch/optim/adam.py``, no weight decay, no
amsgrad, ``maximize=False``) with the same operations in the same order, so on the CPU it gives
bit-identical parameters (``tests/test_tto_adam.py`` holds it to ``torch.optim.Adam``):

    m <- lerp(m, g, 1 - b1);  v <- b2 v + (1 - b2) g^2
    p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)

``cosine_lr`` is the closed form that ``torch.optim.lr_scheduler.CosineAnnealingLR`` approximates
with its recursion (equal to rounding).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import Tensor

__all__ = ["Adam", "cosine_lr"]


class Adam:
    """Adam over ``params`` (tensors with ``requires_grad``); parameters without a gradient at a
    step are left alone and their step count does not advance, as in torch."""

    def __init__(self, params: Iterable[Tensor], lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        self.params = list(params)
        if not all(isinstance(p, Tensor) and p.requires_grad for p in self.params):
            raise ValueError("Adam needs tensors that require grad")
        if not (lr >= 0.0 and eps >= 0.0 and 0.0 <= betas[0] < 1.0 and 0.0 <= betas[1] < 1.0):
            raise ValueError(f"invalid Adam settings lr={lr} betas={betas} eps={eps}")
        self.lr, self.betas, self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        self.state: list[dict] = [{} for _ in self.params]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self, lr: float | None = None) -> None:
        """One update at ``lr`` (default: the constructor's)."""
        lr = self.lr if lr is None else float(lr)
        b1, b2 = self.betas
        for p, st in zip(self.params, self.state):
            if p.grad is None:
                continue
            g = p.grad
            if not st:
                st["step"] = 0
                st["m"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                st["v"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            st["step"] += 1
            t = float(st["step"])
            st["m"].lerp_(g, 1 - b1)
            st["v"].mul_(b2).addcmul_(g, g, value=1 - b2)
            step_size = lr / (1 - b1**t)
            denom = (st["v"].sqrt() / (1 - b2**t) ** 0.5).add_(self.eps)
            p.addcdiv_(st["m"], denom, value=-step_size)


def cosine_lr(lr: float, step: int, steps: int, eta_min: float) -> float:
    """Learning rate of step ``step`` (0-based) of a cosine decay from ``lr`` to ``eta_min`` over
    ``steps`` steps: eta_min + (lr - eta_min) (1 + cos(pi step / steps)) / 2."""
    return eta_min + (lr - eta_min) * (1 + math.cos(math.pi * step / steps)) / 2
