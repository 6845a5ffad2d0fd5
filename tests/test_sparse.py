"""Sparse conv: torch backend vs dense conv3d, torch vs spconv (forward and backward), gradcheck."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from voxeltto.core.parity import sparse_coords as _coords
from voxeltto.head.sparse import (
    DownConv3d,
    SparseTensor,
    SubMConv3d,
    UpConv3d,
    resolve_backend,
    spconv_backend,
)
from voxeltto.head.sparse import torch_backend as tb
from voxeltto.head.sparse.modules import dense_reference

needs_spconv = pytest.mark.skipif(not spconv_backend.available(), reason="spconv not installed")


def _dense(feats, coords, lo, ext):
    d = feats.new_zeros(1, feats.shape[1], *ext)
    c = coords[:, 1:] - lo
    d[0, :, c[:, 0], c[:, 1], c[:, 2]] = feats.t()
    return d


def test_subm_matches_dense_conv3d():
    torch.manual_seed(0)
    c = _coords()
    x = SparseTensor.from_coords(torch.randn(len(c), 5), c, backend="torch")
    conv = SubMConv3d(5, 7)
    torch.nn.init.normal_(conv.bias)
    y = conv(x)
    assert torch.equal(y.coords, c)
    torch.testing.assert_close(y.feats, dense_reference(x, conv.weight, conv.bias), atol=1e-5, rtol=1e-5)
    conv5 = SubMConv3d(5, 2, kernel_size=5)
    torch.testing.assert_close(conv5(x).feats, dense_reference(x, conv5.weight, None) + conv5.bias,
                               atol=1e-5, rtol=1e-5)


def test_down_and_up_match_dense_strided_convs():
    torch.manual_seed(1)
    c = _coords(seed=1)
    feats = torch.randn(len(c), 4)
    x = SparseTensor.from_coords(feats, c, backend="torch")
    down, up = DownConv3d(4, 6), UpConv3d(6, 3)
    y = down(x)
    parents = torch.unique(torch.cat([c[:, :1], torch.div(c[:, 1:], 2, rounding_mode="floor")], 1), dim=0)
    assert torch.equal(y.coords, parents)  # no dilation: exactly unique(floor(c / 2))
    assert y.stride == 2
    lo = torch.div(c[:, 1:].min(0).values, 2, rounding_mode="floor") * 2  # even origin keeps parents
    ext = ((c[:, 1:].max(0).values - lo + 2) // 2 * 2).tolist()
    ref = F.conv3d(_dense(feats, c, lo, ext), down.weight.permute(0, 4, 1, 2, 3), down.bias, stride=2)
    pc = y.coords[:, 1:] - lo // 2
    torch.testing.assert_close(y.feats, ref[0, :, pc[:, 0], pc[:, 1], pc[:, 2]].t(), atol=1e-5, rtol=1e-5)
    z = up(y, x)
    assert torch.equal(z.coords, c)
    refu = F.conv_transpose3d(_dense(y.feats, y.coords, lo // 2, [e // 2 for e in ext]),
                              up.weight.permute(4, 0, 1, 2, 3), up.bias, stride=2)
    fc = c[:, 1:] - lo
    torch.testing.assert_close(z.feats, refu[0, :, fc[:, 0], fc[:, 1], fc[:, 2]].t(), atol=1e-5, rtol=1e-5)


def test_batches_do_not_mix():
    torch.manual_seed(2)
    c = _coords(n=200, seed=2, batch=2)
    f = torch.randn(len(c), 3)
    conv, down = SubMConv3d(3, 4), DownConv3d(3, 4)
    both = conv(SparseTensor.from_coords(f, c, backend="torch"))
    yb = down(SparseTensor.from_coords(f, c, backend="torch"))
    for b in (0, 1):
        m = c[:, 0] == b
        one = conv(SparseTensor.from_coords(f[m], c[m], backend="torch"))
        torch.testing.assert_close(both.feats[m], one.feats)
        d1 = down(SparseTensor.from_coords(f[m], c[m], backend="torch"))
        torch.testing.assert_close(yb.feats[yb.coords[:, 0] == b], d1.feats)


def test_gradcheck_float64_torch_backend():
    torch.manual_seed(3)
    c = _coords(n=40, extent=4, seed=3)
    f = torch.randn(len(c), 2, dtype=torch.float64, requires_grad=True)
    conv, down, up = SubMConv3d(2, 2).double(), DownConv3d(2, 3).double(), UpConv3d(3, 2).double()

    x0 = SparseTensor.from_coords(f.detach(), c, backend="torch")  # rulebooks built once, shared

    def fn(f, w1, w2, w3):
        x = x0.replace(f)
        y = tb.subm_conv3d(x, w1, None)
        z = tb.down_conv3d(y, w2, None)
        return tb.inverse_conv3d(z, w3, None, y).feats

    ws = [m.weight.detach().clone().requires_grad_() for m in (conv, down, up)]
    assert torch.autograd.gradcheck(fn, (f, *ws), fast_mode=True)


@pytest.mark.parametrize("k", [3, 5])
def test_rulebook_matches_gather_reference_forward_and_backward(k):
    torch.manual_seed(7)
    c = _coords(n=500, extent=11, seed=7, batch=2)
    f0 = torch.randn(len(c), 6)
    w = torch.randn(5, k, k, k, 6) * 0.2
    b = torch.randn(5)
    ramp = torch.linspace(-1, 1, len(c) * 5).view(len(c), 5)
    out = {}
    for impl in tb.SUBM_IMPLS:
        f, wi, bi = (t.clone().requires_grad_() for t in (f0, w, b))
        y = tb.subm_conv3d(SparseTensor.from_coords(f, c, backend="torch"), wi, bi, impl=impl).feats
        (y * ramp).sum().backward()
        out[impl] = (y.detach(), f.grad, wi.grad, bi.grad)
    for a, r in zip(out["rulebook"], out["gather"]):
        torch.testing.assert_close(a, r, atol=1e-5, rtol=1e-5)
    # each existing pair once: the rulebook holds exactly the table's present taps, none of the centre
    x = SparseTensor.from_coords(f0, c, backend="torch")
    rules, table = tb._rulebook(x, k), tb._neighbour_table(x, k)
    centre = k**3 // 2
    assert len(rules[centre][0]) == 0
    for t, (rows_in, rows_out) in enumerate(rules):
        if t != centre:
            assert torch.equal(rows_out, torch.nonzero(table[:, t] < len(c)).squeeze(1))
            assert torch.equal(rows_in, table[rows_out, t])


def test_rulebook_is_deterministic_and_chunk_independent(monkeypatch):
    torch.manual_seed(8)
    c = _coords(n=600, extent=12, seed=8)
    f, w = torch.randn(len(c), 8), torch.randn(4, 3, 3, 3, 8)
    x = SparseTensor.from_coords(f, c, backend="torch")
    ref = tb.subm_conv3d(x, w, None, impl="rulebook").feats
    assert torch.equal(tb.subm_conv3d(x, w, None, impl="rulebook").feats, ref)
    monkeypatch.setattr(tb, "_CHUNK_ELEMS", 8 * 7)  # 7 pairs per chunk: many index_add_ calls per tap
    torch.testing.assert_close(tb.subm_conv3d(x, w, None, impl="rulebook").feats, ref, atol=1e-6, rtol=1e-6)


def test_gradcheck_float64_rulebook_and_gather():
    torch.manual_seed(9)
    c = _coords(n=60, extent=5, seed=9)
    x0 = SparseTensor.from_coords(torch.zeros(len(c), 3, dtype=torch.float64), c, backend="torch")
    f = torch.randn(len(c), 3, dtype=torch.float64, requires_grad=True)
    w = (torch.randn(2, 3, 3, 3, 3, dtype=torch.float64) * 0.3).requires_grad_()
    b = torch.randn(2, dtype=torch.float64, requires_grad=True)
    for impl in tb.SUBM_IMPLS:
        def fn(f, w, b, impl=impl):
            return tb.subm_conv3d(x0.replace(f), w, b, impl=impl).feats

        assert torch.autograd.gradcheck(fn, (f, w, b))


def test_use_subm_impl_switches_the_default_and_auto_picks_by_size():
    assert tb.SUBM_IMPL == "auto"
    with tb.use_subm_impl("gather"):
        assert tb.SUBM_IMPL == "gather"
    assert tb.SUBM_IMPL == "auto"
    torch.manual_seed(10)
    for n, ch, picked in ((200, 4, "gather"), (3000, 16, "rulebook")):
        c = _coords(n=n, extent=20, seed=10)
        assert (len(c) * ch < tb.AUTO_GATHER_BELOW) == (picked == "gather")
        x = SparseTensor.from_coords(torch.randn(len(c), ch), c, backend="torch")
        w = torch.randn(2, 3, 3, 3, ch)
        assert torch.equal(tb.subm_conv3d(x, w, None).feats, tb.subm_conv3d(x, w, None, impl=picked).feats)
    with pytest.raises(ValueError, match="unknown subm impl"):
        tb.subm_conv3d(SparseTensor.from_coords(torch.zeros(2, 1), torch.zeros(2, 3, dtype=torch.long)),
                       torch.zeros(1, 3, 3, 3, 1), None, impl="dense")


def test_resolve_backend():
    assert resolve_backend("auto", "cpu") == "torch"
    with pytest.raises(ValueError, match="unknown sparse backend"):
        resolve_backend("minkowski", "cpu")
    with pytest.raises(ValueError, match="channels"):
        SubMConv3d(3, 4)(SparseTensor.from_coords(torch.zeros(2, 5), torch.zeros(2, 3, dtype=torch.long)))


@needs_spconv
@pytest.mark.parametrize("impl", tb.SUBM_IMPLS)
@pytest.mark.parametrize("seed", [4, 5, 6])
def test_spconv_matches_torch_forward_and_backward(seed, impl):
    with tb.use_subm_impl(impl):
        _spconv_matches_torch(seed)


def _spconv_matches_torch(seed):
    torch.manual_seed(seed)
    c = _coords(n=400, extent=10, seed=seed, batch=2)
    f0 = torch.randn(len(c), 4)
    sub, down, sub2, up = SubMConv3d(4, 8), DownConv3d(8, 16), SubMConv3d(16, 16), UpConv3d(16, 8)
    outs = {}
    for backend in ("torch", "spconv"):
        for m in (sub, down, sub2, up):
            m.zero_grad()
        f = f0.clone().requires_grad_()
        x = SparseTensor.from_coords(f, c, backend=backend, levels=4)
        y = sub(x)
        z = sub2(down(y))
        u = up(z, y)
        assert torch.equal(u.coords, c)
        order = torch.argsort(z.coords[:, 0] * 10**6 + z.coords[:, 1] * 10**4 + z.coords[:, 2] * 100
                              + z.coords[:, 3])
        ramp = torch.linspace(-1, 1, u.feats.numel()).view_as(u.feats)
        loss = (u.feats * ramp).sum() + z.feats.pow(2).sum()
        with spconv_backend.single_thread():  # spconv's CPU kernels race with more threads
            loss.backward()
        outs[backend] = dict(y=y.feats.detach(), z=z.feats[order].detach(), zc=z.coords[order],
                             u=u.feats.detach(),
                             gf=f.grad.clone(), gw=[m.weight.grad.clone() for m in (sub, down, sub2, up)],
                             gb=[m.bias.grad.clone() for m in (sub, down, sub2, up)])
    a, b = outs["torch"], outs["spconv"]
    assert torch.equal(a["zc"], b["zc"])
    for k in ("y", "z", "u"):
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a["gf"], b["gf"], atol=1e-4, rtol=1e-4)
    for ga, gb in zip(a["gw"] + a["gb"], b["gw"] + b["gb"]):
        torch.testing.assert_close(ga, gb, atol=1e-4, rtol=1e-4)
