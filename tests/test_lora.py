"""LoRA adapters on DA3's qkv projections: exact no-op at init, only adapters train, save/load,
prefix caching, fp32 adapters over a bf16 base."""

from __future__ import annotations

import pytest
import torch

from test_vfm_units import random_net
from voxeltto.vfm.attention import Attention
from voxeltto.vfm.lora import (
    LoRAQKV,
    add_lora,
    disable_lora,
    enable_lora,
    forward_from_prefix,
    frozen_prefix,
    get_adapters,
    gradient_probe,
    init_from_gradient_probe,
    load_adapters,
    lora_param_count,
    remove_lora,
    reset_lora,
    save_adapters,
)

H, W = 28, 42


def _inputs(seed=0, views=3):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(1, views, 3, H, W, generator=g)


def _outs(o):
    return [o.depth, o.depth_conf, o.extrinsics, o.intrinsics, o.ray] + [p for p, _ in o.feats]


def _loss(o):
    return o.depth.log().mean() + o.pose_enc.square().mean()


def test_zero_b_is_exactly_frozen_and_state_dict_unchanged():
    net = random_net()
    x = _inputs()
    keys = list(net.state_dict())
    with torch.no_grad():
        ref = net(x)
    adapters = add_lora(net, rank=8)
    assert list(net.state_dict()) == keys  # adapters stay out of the checkpoint keys
    assert adapters.block_ids == list(range(net.cfg.alt_start, net.cfg.depth))
    assert not any(p.requires_grad for p in net.parameters())
    with torch.no_grad():
        out = net(x)
    for a, b in zip(_outs(out), _outs(ref)):
        assert torch.equal(a, b)
    C = net.cfg.embed_dim
    assert lora_param_count(net) == len(adapters.block_ids) * (8 * C + 3 * C * 8)


def test_one_step_changes_only_adapters_then_disable_restores():
    net = random_net()
    x = _inputs(1)
    with torch.no_grad():
        ref = net(x)
    base = {k: v.clone() for k, v in net.state_dict().items()}
    adapters = add_lora(net)
    before = {k: v.clone() for k, v in adapters.state_dict().items()}
    opt = torch.optim.Adam(adapters.parameters(), lr=1e-2)
    _loss(net(x)).backward()
    opt.step()
    assert all(torch.equal(base[k], v) for k, v in net.state_dict().items())
    changed = [k for k, v in adapters.state_dict().items() if not torch.equal(before[k], v)]
    assert changed and all(".B_" in k for k in changed)  # dL/dA = 0 while B = 0
    with torch.no_grad():
        moved = net(x)
        assert not torch.allclose(moved.depth, ref.depth)
        disable_lora(net)
        off = net(x)
        enable_lora(net)
        on = net(x)
    for a, b in zip(_outs(off), _outs(ref)):
        assert torch.equal(a, b)
    torch.testing.assert_close(on.depth, moved.depth, rtol=0, atol=0)
    reset_lora(net)
    with torch.no_grad():
        assert torch.equal(net(x).depth, ref.depth)


def test_save_load_roundtrip(tmp_path):
    net = random_net()
    x = _inputs(2)
    adapters = add_lora(net, rank=4, blocks=[3, 5], alpha=8.0)
    with torch.no_grad():
        for p in adapters.parameters():
            p.normal_(0, 0.05)
        ref = net(x)
    path = tmp_path / "lora.safetensors"
    save_adapters(net, path)
    remove_lora(net)
    assert get_adapters(net) is None
    with torch.no_grad():
        assert not torch.equal(net(x).depth, ref.depth)
    back = load_adapters(net, path)
    assert back.block_ids == [3, 5] and back.rank == 4 and back.alpha == 8.0
    with torch.no_grad():
        assert torch.equal(net(x).depth, ref.depth)
    with pytest.raises(FileNotFoundError):
        load_adapters(net, tmp_path / "missing.safetensors")


@pytest.mark.parametrize("posed", [False, True])
def test_prefix_reuse_equals_full_forward_with_grads(posed):
    net = random_net()
    x = _inputs(3)
    ext = K = None
    if posed:
        from test_vfm_units import random_cams

        cams = random_cams(3, H, W, seed=4)
        ext, K = cams.w2c[None], cams.K[None]
    adapters = add_lora(net, blocks=[3, 4, 5])
    with torch.no_grad():
        for p in adapters.parameters():
            p.normal_(0, 0.05)
    prefix = frozen_prefix(net, x, ext, K)
    assert prefix.next_block == 3 and not prefix.x.requires_grad
    full = net(x, ext, K)
    cached = forward_from_prefix(net, prefix)
    for a, b in zip(_outs(cached), _outs(full)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    _loss(cached).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in adapters.parameters())
    # reuse across steps: the prefix is untouched by backward
    again = forward_from_prefix(net, prefix)
    torch.testing.assert_close(again.depth, full.depth, rtol=0, atol=0)


def test_fp32_adapter_over_bf16_base():
    torch.manual_seed(0)
    attn = Attention(32, 2, qk_norm=True).to(torch.bfloat16)
    lora = LoRAQKV(32, rank=4)
    attn.lora = lora
    assert "lora" not in dict(attn.named_children()) and lora.A.dtype == torch.float32
    x = torch.randn(2, 5, 32, dtype=torch.bfloat16)
    y0 = attn(x)
    with torch.no_grad():
        lora.B_v.normal_()
    y = attn(x)
    assert y.dtype == torch.bfloat16 and not torch.equal(y, y0)
    y.float().square().mean().backward()
    assert lora.B_v.grad.dtype == torch.float32 and torch.isfinite(lora.B_v.grad).all()
    assert attn.qkv.weight.grad is not None  # base not frozen here; adapters do not block it
    # under bf16 autocast (as the CUDA path runs the backbone) the adapter still computes in fp32
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert attn.qkv(x.float()).dtype == torch.bfloat16
        assert lora(x.float()).dtype == torch.float32


def test_bad_lora_args():
    net = random_net()
    with pytest.raises(ValueError, match="subset"):
        add_lora(net, blocks=[99])
    with pytest.raises(ValueError, match="rank"):
        add_lora(net, rank=0)
    with pytest.raises(ValueError, match="add_lora"):
        disable_lora(net)


def test_gradient_checkpointing_gives_the_same_adapter_gradients():
    net = random_net()
    x = _inputs(5)
    adapters = add_lora(net)
    with torch.no_grad():
        for p in adapters.parameters():
            p.normal_(0, 0.05)
    grads = []
    for ckpt in (False, True):
        net.set_gradient_checkpointing(ckpt)
        adapters.zero_grad()
        _loss(net(x)).backward()
        grads.append([p.grad.clone() for p in adapters.parameters()])
    net.set_gradient_checkpointing(False)
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


def test_gradient_probe_init_takes_the_top_singular_subspace_and_matching_b_grads():
    net = random_net()
    x = _inputs(views=3)
    rank = 4
    adapters = add_lora(net, rank=rank, alpha=8.0)  # scale 2: the B gradients must carry it
    prefix = frozen_prefix(net, x)
    with torch.no_grad():
        frozen = forward_from_prefix(net, prefix).pose_enc
    gradient_probe(adapters)
    out = forward_from_prefix(net, prefix)
    assert torch.equal(out.pose_enc, frozen)  # the probe is a zero delta
    _loss(out).backward()
    G = {k: m.probe.grad.clone() for k, m in adapters.layers.items()}
    init_from_gradient_probe(adapters)
    injected = {}
    for k, m in adapters.layers.items():
        assert m.probe is None
        assert torch.allclose(m.A @ m.A.t(), torch.eye(rank), atol=1e-5)  # orthonormal rows
        S = torch.linalg.svdvals(G[k])
        # A spans the top-rank right-singular subspace: G keeps the top singular values' energy
        assert torch.allclose((G[k] @ m.A.t()).square().sum(), S[:rank].square().sum(), rtol=1e-4)
        injected[k] = [B.grad.clone() for B in (m.B_q, m.B_k, m.B_v)]
    # the injected B gradients are what a backward pass with the new A gives (B = 0 still)
    for p in adapters.parameters():
        p.grad = None
    _loss(forward_from_prefix(net, prefix)).backward()
    for k, m in adapters.layers.items():
        for B, g in zip((m.B_q, m.B_k, m.B_v), injected[k]):
            assert torch.allclose(B.grad, g, rtol=1e-4, atol=1e-8)
            assert g.abs().max() > 0
    with pytest.raises(ValueError, match="gradient_probe"):
        init_from_gradient_probe(adapters)
