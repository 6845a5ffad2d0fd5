"""Multi-head self-attention with a fused qkv projection, optional qk-norm and 2D RoPE.

A LoRA adapter (see :mod:`voxeltto.vfm.lora`) can be attached to ``qkv``; it is held outside
the module's parameters and state dict, so official checkpoints load with ``strict=True``
whether or not adapters exist.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from .rope import apply_rope

__all__ = ["Attention"]


class Attention(nn.Module):
    """x: (B, T, C) -> (B, T, C). ``rope``: optional (cos, sin) tables (T, head_dim)."""

    def __init__(self, dim: int, num_heads: int, qk_norm: bool = False, qkv_bias: bool = True) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        # qk-norm uses nn.LayerNorm's default eps (1e-5), as DA3
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)
        self.lora = None  # set by voxeltto.vfm.lora (a plain attribute, not a submodule)

    def __setattr__(self, name, value):
        if name == "lora":  # keep adapters out of parameters() / state_dict()
            object.__setattr__(self, name, value)
        else:
            super().__setattr__(name, value)

    def qkv_proj(self, x: Tensor) -> Tensor:
        out = self.qkv(x)
        if self.lora is not None and self.lora.enabled:
            out = out + self.lora(x).to(out.dtype)
        return out

    def forward(self, x: Tensor, rope: tuple[Tensor, Tensor] | None = None) -> Tensor:
        B, T, C = x.shape
        qkv = self.qkv_proj(x).reshape(B, T, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            cos, sin = rope
            q = apply_rope(q, cos.to(q.dtype), sin.to(q.dtype))
            k = apply_rope(k, cos.to(k.dtype), sin.to(k.dtype))
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(B, T, C))
