"""Reference-view selection (DA3): pick one view from the class tokens and move it to slot 0.

Selection acts only with >= 3 views and no camera conditioning; outputs are put back in input
order with :func:`restore_order`.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["STRATEGIES", "MIN_VIEWS_FOR_SELECTION", "select_reference_view", "reorder", "restore_order"]

STRATEGIES = ("first", "middle", "saddle_balanced", "saddle_sim_range")
MIN_VIEWS_FOR_SELECTION = 3


def select_reference_view(x: Tensor, strategy: str = "saddle_balanced") -> Tensor:
    """x: (B, S, T, C) tokens (token 0 = class token) -> (B,) long index of the reference view."""
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown reference-view strategy {strategy!r}; use one of {STRATEGIES}")
    B, S = x.shape[:2]
    if S <= 1 or strategy == "first":
        return torch.zeros(B, dtype=torch.long, device=x.device)
    if strategy == "middle":
        return torch.full((B,), S // 2, dtype=torch.long, device=x.device)
    cls = x[:, :, 0]
    unit = cls / cls.norm(dim=-1, keepdim=True)
    sim = unit @ unit.transpose(1, 2) - torch.eye(S, device=x.device, dtype=x.dtype)
    if strategy == "saddle_sim_range":
        return (sim.max(dim=-1).values - sim.min(dim=-1).values).argmax(dim=1)

    def to_unit_range(m: Tensor) -> Tensor:
        lo = m.min(dim=1, keepdim=True).values
        hi = m.max(dim=1, keepdim=True).values
        return (m - lo) / (hi - lo + 1e-8)

    # the view whose mean similarity, token norm and token variance are all closest to the middle
    score = ((to_unit_range(sim.sum(dim=-1) / (S - 1)) - 0.5).abs()
             + (to_unit_range(cls.norm(dim=-1)) - 0.5).abs()
             + (to_unit_range(unit.var(dim=-1)) - 0.5).abs())
    return score.argmin(dim=1)


def _order(S: int, ref: Tensor) -> Tensor:
    """(B, S) gather index: [ref, 0, 1, .., ref-1, ref+1, ..]."""
    pos = torch.arange(S, device=ref.device)[None].expand(ref.shape[0], -1)
    idx = torch.where((pos > 0) & (pos <= ref[:, None]), pos - 1, pos)
    idx = idx.clone()
    idx[:, 0] = ref
    return idx


def reorder(x: Tensor, ref: Tensor) -> Tensor:
    """(B, S, ...) with view ``ref[b]`` first, the others in their order."""
    if x.shape[1] <= 1:
        return x
    idx = _order(x.shape[1], ref)
    return x[torch.arange(x.shape[0], device=x.device)[:, None], idx]


def restore_order(x: Tensor, ref: Tensor) -> Tensor:
    """Inverse of :func:`reorder`."""
    if x.shape[1] <= 1:
        return x
    idx = _order(x.shape[1], ref)
    inv = torch.argsort(idx, dim=1)
    return x[torch.arange(x.shape[0], device=x.device)[:, None], inv]
