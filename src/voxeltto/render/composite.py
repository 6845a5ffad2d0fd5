"""Front-to-back alpha compositing of per-pixel Gaussian lists (3DGS rule), vectorised.

alpha: (..., L) in list order (0 = skipped); the Gaussian whose inclusive transmittance would
fall below T_MIN is not composited and ends the pixel. Works in log transmittance.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .project import T_MIN

__all__ = ["composite"]

_LOG_T_MIN = math.log(T_MIN)


def composite(alpha: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Weights w_i = alpha_i T_i (..., L), log T_final (...,) and the composited mask (..., L)."""
    la = torch.log1p(-alpha)
    cum = torch.cumsum(la, dim=-1)
    used = cum >= _LOG_T_MIN  # inclusive T is monotone, so this is "before termination"
    la_used = torch.where(used, la, torch.zeros_like(la))
    log_t_excl = cum - la
    w = torch.where(used, alpha * torch.exp(log_t_excl), torch.zeros_like(alpha))
    return w, la_used.sum(-1), used & (alpha > 0)
