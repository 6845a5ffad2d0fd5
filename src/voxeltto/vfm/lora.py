"""LoRA adapters on the fused qkv projections of DA3's alternating-attention blocks (for TTO).

Per adapted block one shared down-projection A (r x C) and three up-projections B_q, B_k, B_v
(C x r each, zero at init, so an untrained adapter changes nothing):

    qkv(x) + scale * [B_q A x, B_k A x, B_v A x],   scale = alpha / r

A is kaiming-uniform by default; :func:`gradient_probe` / :func:`init_from_gradient_probe` set it
instead to the top-r right-singular vectors of the loss gradient with respect to the whole qkv
weight (the subspace the first full-weight step would move; LoRA-GA-style, B still 0).

Adapters are float32 whatever the frozen base runs in (bf16 on CUDA) and live in a separate
:class:`LoRAAdapters` module, outside ``DA3Net.state_dict()``: official checkpoints still load
strictly and adapters are saved/loaded alone (safetensors).

    adapters = add_lora(net, rank=8)            # blocks alt_start.. by default
    opt = torch.optim.Adam(adapters.parameters(), 1e-3)
    prefix = frozen_prefix(net, images)         # blocks before the first adapted one, run once
    out = forward_from_prefix(net, prefix)      # each TTO step
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import Tensor, nn

from voxeltto.io.atomic import atomic_write_bytes

__all__ = ["LoRAQKV", "LoRAAdapters", "add_lora", "remove_lora", "get_adapters", "enable_lora",
           "disable_lora", "reset_lora", "save_adapters", "load_adapters", "lora_param_count",
           "count_lora_params_for", "frozen_prefix", "forward_from_prefix", "gradient_probe",
           "init_from_gradient_probe", "LORA_LAYER_POLICIES", "lora_block_ids"]


# Named placements of the adapters (``TTOConfig.lora_layers``), resolved per VFM by lora_block_ids.
LORA_LAYER_POLICIES = ("alternating", "paper")


def lora_block_ids(cfg, policy: str = "alternating") -> list[int]:
    """0-based indices of the blocks a placement policy adapts in a VFM of config ``cfg`` (a DA3Config).

    * ``"alternating"`` (the default of :func:`add_lora`): blocks ``alt_start .. depth - 1``, the
      alternating-attention part (camera tokens from ``alt_start`` on): 27 blocks (13..39) for the
      40-block DA3-GIANT, 8 (4..11) for da3-small/base, 16 (8..23) for da3-large.
    * ``"paper"``: the paper's text, "layers 13-40 of 40", read as 1-based layer numbers: 0-based
      ``alt_start - 1 .. depth - 1``, i.e. also the last per-view block before the alternating part
      (where the reference view is chosen): 28 blocks (12..39) for DA3-GIANT; the same rule for any
      depth (3..11 for da3-small/base, 7..23 for da3-large).
    """
    if policy == "alternating":
        first = cfg.alt_start
    elif policy == "paper":
        first = max(cfg.alt_start - 1, 0)
    else:
        raise ValueError(f"unknown LoRA layer policy {policy!r}; use one of {LORA_LAYER_POLICIES}")
    return list(range(first, cfg.depth))


class LoRAQKV(nn.Module):
    """x (..., C) -> (..., 3C) low-rank delta of a fused qkv projection (float32)."""

    def __init__(self, dim: int, rank: int = 8, alpha: float | None = None) -> None:
        super().__init__()
        if rank <= 0:
            raise ValueError(f"LoRA rank must be positive, got {rank}")
        self.rank = rank
        self.scale = (alpha if alpha is not None else rank) / rank
        self.A = nn.Parameter(torch.empty(rank, dim))
        self.B_q = nn.Parameter(torch.zeros(dim, rank))
        self.B_k = nn.Parameter(torch.zeros(dim, rank))
        self.B_v = nn.Parameter(torch.zeros(dim, rank))
        self.enabled = True
        self.probe: Tensor | None = None  # (3C, C) zero delta whose .grad is dL/dW_qkv (gradient_probe)
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        with torch.no_grad():
            # kaiming-uniform down-projection (as common LoRA), zero up-projections
            bound = 1.0 / math.sqrt(self.A.shape[1])
            self.A.uniform_(-bound, bound, generator=generator)
            for B in (self.B_q, self.B_k, self.B_v):
                B.zero_()

    def forward(self, x: Tensor) -> Tensor:
        # float32 even inside the frozen base's bf16 autocast region
        with torch.autocast(device_type=x.device.type, enabled=False):
            h = x.float() @ self.A.t()
            B = torch.cat([self.B_q, self.B_k, self.B_v], dim=0)
            out = (h @ B.t()) * self.scale
            if self.probe is not None:
                out = out + x.float() @ self.probe.t()
            return out

    def init_from_gradient(self, G: Tensor) -> None:
        """A := the top-r right-singular vectors of G = dL/dW_qkv (3C, C), orthonormal rows (rows
        beyond C keep their init); with B = 0 the B gradient is then scale * G_{q,k,v} A^T, which
        is written to the B's .grad (what a backward pass with this A gives)."""
        with torch.no_grad():
            G = G.to(self.A)
            _, _, Vh = torch.linalg.svd(G, full_matrices=False)
            k = min(self.rank, Vh.shape[0])
            self.A[:k] = Vh[:k]
            C = self.A.shape[1]
            for i, B in enumerate((self.B_q, self.B_k, self.B_v)):
                B.grad = self.scale * G[i * C:(i + 1) * C] @ self.A.t()


class LoRAAdapters(nn.Module):
    """All adapters of one network, keyed by block index (``"blocks.<i>"``)."""

    def __init__(self, blocks: list[int], dim: int, rank: int, alpha: float | None) -> None:
        super().__init__()
        self.block_ids = sorted(blocks)
        self.rank = rank
        self.alpha = alpha
        self.layers = nn.ModuleDict({str(i): LoRAQKV(dim, rank, alpha) for i in self.block_ids})

    @property
    def first_block(self) -> int:
        return self.block_ids[0]


def add_lora(net, rank: int = 8, blocks: list[int] | None = None, alpha: float | None = None,
             seed: int = 0) -> LoRAAdapters:
    """Attach fresh adapters to ``net`` (a DA3Net); default blocks: every block from alt_start
    (:func:`lora_block_ids` names the other placements).

    The base network is frozen (requires_grad False). Returns the adapters (float32, on the
    network's device); they are also reachable with :func:`get_adapters`.
    """
    vit = net.vit
    cfg = net.cfg
    if blocks is None:
        blocks = lora_block_ids(cfg)  # "alternating": alt_start .. depth - 1
    if not blocks or any(not 0 <= i < cfg.depth for i in blocks):
        raise ValueError(f"LoRA blocks {blocks} must be a non-empty subset of 0..{cfg.depth - 1}")
    if get_adapters(net) is not None:
        remove_lora(net)
    net.requires_grad_(False)
    adapters = LoRAAdapters(list(blocks), cfg.embed_dim, rank, alpha)
    gen = torch.Generator().manual_seed(seed)
    for m in adapters.layers.values():
        m.reset_parameters(gen)
    adapters.to(device=vit.pos_embed.device, dtype=torch.float32)
    for i in adapters.block_ids:
        vit.blocks[i].attn.lora = adapters.layers[str(i)]
    object.__setattr__(net, "_lora_adapters", adapters)
    return adapters


def gradient_probe(adapters: LoRAAdapters) -> None:
    """Attach a zero full-rank delta to every adapter: after the next loss.backward() its .grad
    is the loss gradient with respect to that block's qkv weight (the outputs are unchanged)."""
    for m in adapters.layers.values():
        C = m.A.shape[1]
        m.probe = torch.zeros(3 * C, C, device=m.A.device, dtype=torch.float32, requires_grad=True)


def init_from_gradient_probe(adapters: LoRAAdapters) -> None:
    """After :func:`gradient_probe` and a backward pass with all B = 0: every A := the top-r
    right-singular vectors of its block's qkv gradient, the B gradients set to match, probes removed."""
    for m in adapters.layers.values():
        if m.probe is None or m.probe.grad is None:
            raise ValueError("init_from_gradient_probe needs gradient_probe and a backward pass first")
        if any(bool(B.detach().abs().max() > 0) for B in (m.B_q, m.B_k, m.B_v)):
            raise ValueError("the gradient initialisation needs untrained adapters (B = 0)")
        G = m.probe.grad
        m.probe = None
        m.init_from_gradient(G)


def get_adapters(net) -> LoRAAdapters | None:
    return net.__dict__.get("_lora_adapters")


def _require(net) -> LoRAAdapters:
    a = get_adapters(net)
    if a is None:
        raise ValueError("this network has no LoRA adapters; call add_lora(net) first")
    return a


def remove_lora(net) -> None:
    for blk in net.vit.blocks:
        blk.attn.lora = None
    net.__dict__.pop("_lora_adapters", None)


def enable_lora(net, on: bool = True) -> None:
    for m in _require(net).layers.values():
        m.enabled = on


def disable_lora(net) -> None:
    enable_lora(net, False)


def reset_lora(net, seed: int = 0) -> None:
    """Back to the untrained state (A re-drawn from ``seed``, B = 0): the frozen model's outputs."""
    gen = torch.Generator().manual_seed(seed)
    for m in _require(net).layers.values():
        m.reset_parameters(gen)
        m.enabled = True


def lora_param_count(net_or_adapters) -> int:
    a = net_or_adapters if isinstance(net_or_adapters, LoRAAdapters) else _require(net_or_adapters)
    return sum(p.numel() for p in a.parameters())


def count_lora_params_for(cfg, rank: int = 8, blocks: list[int] | None = None) -> int:
    """Adapter parameters for a config without building it: per block r*C (A) + 3*C*r (B)."""
    n = len(blocks) if blocks is not None else cfg.depth - cfg.alt_start
    return n * 4 * rank * cfg.embed_dim


def save_adapters(net_or_adapters, path: str | Path) -> None:
    """Adapters only, as safetensors (atomic write), with rank/alpha/blocks in the metadata."""
    from safetensors.torch import save


    a = net_or_adapters if isinstance(net_or_adapters, LoRAAdapters) else _require(net_or_adapters)
    tensors = {k: v.detach().float().cpu().contiguous() for k, v in a.state_dict().items()}
    meta = {"rank": str(a.rank), "alpha": "" if a.alpha is None else str(a.alpha),
            "blocks": ",".join(map(str, a.block_ids)), "format": "voxeltto-lora-qkv-1"}
    atomic_write_bytes(path, save(tensors, metadata=meta))


def load_adapters(net, path: str | Path) -> LoRAAdapters:
    """Attach the adapters saved in ``path`` to ``net`` (replacing any present)."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"LoRA adapter file not found: {path}")
    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if meta.get("format") != "voxeltto-lora-qkv-1":
        raise ValueError(f"{path} is not a VoxelTTO LoRA adapter file (metadata {meta})")
    blocks = [int(b) for b in meta["blocks"].split(",")]
    alpha = float(meta["alpha"]) if meta.get("alpha") else None
    adapters = add_lora(net, rank=int(meta["rank"]), blocks=blocks, alpha=alpha)
    adapters.load_state_dict(tensors, strict=True)
    return adapters


def frozen_prefix(net, images: Tensor, extrinsics: Tensor | None = None, intrinsics: Tensor | None = None,
                  ref_view_strategy: str = "saddle_balanced", stop: int | None = None):
    """Run (without gradients) the blocks before the first adapted one; reuse it every step."""
    if stop is None:
        a = get_adapters(net)
        stop = a.first_block if a is not None else net.cfg.depth
    with torch.no_grad():
        state = net.begin(images, extrinsics, intrinsics, ref_view_strategy)
        state = net.run_blocks(state, stop)
    return state.detach()


def forward_from_prefix(net, prefix):
    """The full VFM output from a cached prefix state (gradients flow into the adapters)."""
    return net.finish(prefix)
