"""DA3's any-view DinoV2 ViT: per-view blocks, then alternating per-view / all-view attention.

Token layout per view: [camera/class token, patches (row-major)]. Block i is *global* (attends
over every token of every view) when ``i >= alt_start`` and i is odd, else *local* (per view).
At block ``alt_start`` token 0 of every view is replaced by a camera token: the learned
reference/source tokens, or the camera encoder's output when cameras are given. Before block
``alt_start - 1`` a reference view may be chosen and moved to slot 0 (>= 3 views, no cameras).

The forward is split into :meth:`DinoViT.embed` and :meth:`DinoViT.run_blocks` over a
:class:`ViTState`, so a frozen prefix of blocks can be computed once and reused (LoRA TTO).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.utils.checkpoint
from torch import Tensor, nn

from .block import Block
from .patch_embed import PatchEmbed, interpolate_pos_embed
from .ref_view import MIN_VIEWS_FOR_SELECTION, reorder, restore_order, select_reference_view
from .rope import global_positions, local_positions, rope_tables

__all__ = ["DinoViT", "ViTState", "Backbone"]


@dataclass
class ViTState:
    """Activations between blocks. x, local_x: (B, S, T, C); ``next_block`` is the next to run.

    ``ref``: (B,) reference-view index once chosen (None: input order kept);
    ``outputs``: raw (B, S, T, 2C or C) tokens of the out layers already passed, by block index.
    """

    x: Tensor
    local_x: Tensor
    patch_hw: tuple[int, int]
    next_block: int = 0
    ref: Tensor | None = None
    cam_token: Tensor | None = None
    strategy: str = "saddle_balanced"
    outputs: dict[int, Tensor] = field(default_factory=dict)
    image_hw: tuple[int, int] = (0, 0)

    def detach(self) -> ViTState:
        return ViTState(self.x.detach(), self.local_x.detach(), self.patch_hw, self.next_block,
                        self.ref, None if self.cam_token is None else self.cam_token.detach(),
                        self.strategy, {k: v.detach() for k, v in self.outputs.items()}, self.image_hw)


class DinoViT(nn.Module):
    def __init__(self, cfg) -> None:
        super().__init__()
        self.cfg = cfg
        C = cfg.embed_dim
        self.patch_size = cfg.patch_size
        self.patch_embed = PatchEmbed(cfg.patch_size, C)
        grid = cfg.img_size // cfg.patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, C))
        self.camera_token = nn.Parameter(torch.randn(1, 2, C))  # [reference, source]
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, C))
        self.blocks = nn.ModuleList(
            Block(C, cfg.num_heads, mlp_ratio=cfg.mlp_ratio, ffn=cfg.ffn_layer,
                  qk_norm=cfg.qknorm_start != -1 and i >= cfg.qknorm_start, ls_init=1.0, ln_eps=1e-6)
            for i in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(C)  # eps 1e-5 (DA3 builds it without the blocks' 1e-6)
        self.gradient_checkpointing = False
        self._rope_cache: dict = {}

    # -- pieces --------------------------------------------------------------------------------
    def is_global(self, i: int) -> bool:
        return self.cfg.alt_start != -1 and i >= self.cfg.alt_start and i % 2 == 1

    def embed(self, images: Tensor) -> Tensor:
        """images: (B, S, 3, H, W) -> tokens (B, S, 1 + h*w, C)."""
        B, S, _, H, W = images.shape
        x = self.patch_embed(images.reshape(B * S, *images.shape[2:]))
        x = torch.cat([self.cls_token.expand(B * S, -1, -1).to(x.dtype), x], dim=1)
        h, w = H // self.patch_size, W // self.patch_size
        x = x + interpolate_pos_embed(self.pos_embed, h, w).to(x.dtype)
        return x.reshape(B, S, *x.shape[1:])

    def _rope(self, kind: str, h: int, w: int, S: int, device) -> tuple[Tensor, Tensor]:
        key = (kind, h, w, S, str(device))
        if key not in self._rope_cache:
            if kind == "local":
                pos = local_positions(h, w, device)
            else:
                pos = global_positions(h, w, device).repeat(S, 1)
            self._rope_cache[key] = rope_tables(pos, self.cfg.head_dim, self.cfg.rope_freq)
        return self._rope_cache[key]

    def _run_block(self, i: int, x: Tensor, h: int, w: int) -> Tensor:
        B, S, T, C = x.shape
        glob = self.is_global(i)
        use_rope = self.cfg.rope_start != -1 and i >= self.cfg.rope_start and self.cfg.rope_freq > 0
        rope = self._rope("global" if glob else "local", h, w, S, x.device) if use_rope else None
        flat = x.reshape(B, S * T, C) if glob else x.reshape(B * S, T, C)
        blk = self.blocks[i]
        if self.gradient_checkpointing and torch.is_grad_enabled():
            flat = torch.utils.checkpoint.checkpoint(blk, flat, rope, use_reentrant=False)
        else:
            flat = blk(flat, rope)
        return flat.reshape(B, S, T, C)

    def start(self, images: Tensor, cam_token: Tensor | None = None,
              strategy: str = "saddle_balanced") -> ViTState:
        B, S, _, H, W = images.shape
        x = self.embed(images)
        return ViTState(x, x, (H // self.patch_size, W // self.patch_size), 0, None, cam_token, strategy,
                        {}, (H, W))

    def run_blocks(self, state: ViTState, stop: int | None = None) -> ViTState:
        """Run blocks ``state.next_block`` .. ``stop - 1`` (default: to the end)."""
        cfg = self.cfg
        stop = cfg.depth if stop is None else stop
        x, local_x, ref = state.x, state.local_x, state.ref
        outputs = dict(state.outputs)
        h, w = state.patch_hw
        B, S = x.shape[:2]
        for i in range(state.next_block, stop):
            if (i == cfg.alt_start - 1 and S >= MIN_VIEWS_FOR_SELECTION and state.cam_token is None):
                ref = select_reference_view(x, state.strategy)
                x = reorder(x, ref)
                local_x = reorder(local_x, ref)
            if i == cfg.alt_start:
                if state.cam_token is not None:
                    cam = state.cam_token.to(x.dtype)
                else:
                    cam = torch.cat([self.camera_token[:, :1].expand(B, 1, -1),
                                     self.camera_token[:, 1:].expand(B, S - 1, -1)], dim=1).to(x.dtype)
                x = torch.cat([cam[:, :, None], x[:, :, 1:]], dim=2)
                # DA3 writes the camera token into x in place while local_x still aliases x (block
                # alt_start - 1 is always local), so the local half of the outputs sees it too
                local_x = x
            x = self._run_block(i, x, h, w)
            if not self.is_global(i):
                local_x = x
            if i in cfg.out_layers:
                out = torch.cat([local_x, x], dim=-1) if cfg.cat_token else x
                outputs[i] = restore_order(out, ref) if ref is not None else out
        return ViTState(x, local_x, state.patch_hw, stop, ref, state.cam_token, state.strategy, outputs,
                        state.image_hw)

    def collect(self, state: ViTState) -> list[tuple[Tensor, Tensor]]:
        """Per out layer: (patch features (B, S, h*w, 2C), camera token (B, S, 2C)).

        The patch features' second (global) half is passed through the final norm, the first
        half and the camera token are raw, as DA3.
        """
        C = self.cfg.embed_dim
        feats = []
        for i in self.cfg.out_layers:
            if i not in state.outputs:
                raise ValueError(f"out layer {i} was not computed (blocks run up to {state.next_block})")
            out = state.outputs[i]
            cam = out[:, :, 0]
            if out.shape[-1] == 2 * C:
                out = torch.cat([out[..., :C], self.norm(out[..., C:])], dim=-1)
            else:
                out = self.norm(out)
            feats.append((out[:, :, 1:], cam))
        return feats

    def forward(self, images: Tensor, cam_token: Tensor | None = None,
                strategy: str = "saddle_balanced") -> list[tuple[Tensor, Tensor]]:
        return self.collect(self.run_blocks(self.start(images, cam_token, strategy)))


class Backbone(nn.Module):
    """Holds the ViT as ``pretrained`` so state-dict keys read ``backbone.pretrained.*`` as DA3."""

    def __init__(self, cfg) -> None:
        super().__init__()
        self.pretrained = DinoViT(cfg)

    def forward(self, images: Tensor, cam_token: Tensor | None = None,
                strategy: str = "saddle_balanced") -> list[tuple[Tensor, Tensor]]:
        return self.pretrained(images, cam_token, strategy)
