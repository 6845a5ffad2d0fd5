"""LPIPS-VGG plumbing on generated weights (and lpips-package parity when it and its weights exist)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from voxeltto.eval.metrics import LPIPSVGG, LPIPSWeightsMissing, lpips_vgg
from voxeltto.eval.metrics.lpips import TV_CONV_INDICES

# torchvision's vgg16().features as (index, kind): conv at TV_CONV_INDICES, a ReLU after each, pools
_POOLS = {4, 9, 16, 23}
_CHANNELS = [64, 64, 128, 128, 256, 256, 256, 512, 512, 512, 512, 512, 512]


def _fake_vgg_state(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sd = {}
    cin = 3
    for i, c in zip(TV_CONV_INDICES, _CHANNELS):
        # He-scaled so activations neither vanish nor explode through 13 layers
        sd[f"features.{i}.weight"] = torch.randn(c, cin, 3, 3, generator=g) * (2.0 / (9 * cin)) ** 0.5
        sd[f"features.{i}.bias"] = 0.01 * torch.randn(c, generator=g)
        cin = c
    # torchvision's file also has the classifier; it must be ignored
    sd["classifier.0.weight"] = torch.zeros(4, 4)
    return sd


def _fake_lin_state(seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {f"lin{k}.model.1.weight": torch.rand(1, c, 1, 1, generator=g)
            for k, c in enumerate([64, 128, 256, 512, 512])}


def _reference_lpips(x, y, vgg, lin):
    """Direct transcription of lpips.LPIPS(net='vgg', version='0.1')(x, y, normalize=True) on raw dicts,
    walking torchvision's features[0:30] index by index."""
    shift = torch.tensor([-0.030, -0.088, -0.188], dtype=x.dtype).view(1, 3, 1, 1)
    scale = torch.tensor([0.458, 0.448, 0.450], dtype=x.dtype).view(1, 3, 1, 1)
    taps_at = {3, 8, 15, 22, 29}  # the last ReLU of slice1..slice5

    def trunk(z):
        out = []
        h = (2 * z - 1 - shift) / scale
        for i in range(30):
            if i in _POOLS:
                h = F.max_pool2d(h, kernel_size=2, stride=2)
            elif f"features.{i}.weight" in vgg:
                w, b = vgg[f"features.{i}.weight"], vgg[f"features.{i}.bias"]
                h = F.conv2d(h, w.to(z.dtype), b.to(z.dtype), padding=1)
            else:
                h = torch.relu(h)
            if i in taps_at:
                out.append(h)
        return out

    total = 0
    for k, (a, b) in enumerate(zip(trunk(x), trunk(y))):
        na = a / (torch.sqrt((a**2).sum(1, keepdim=True)) + 1e-10)
        nb = b / (torch.sqrt((b**2).sum(1, keepdim=True)) + 1e-10)
        d = F.conv2d((na - nb) ** 2, lin[f"lin{k}.model.1.weight"].to(x.dtype))
        total = total + d.mean(dim=(2, 3))[:, 0]
    return total


@pytest.fixture(scope="module")
def weight_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("lpips")
    vgg, lin = _fake_vgg_state(), _fake_lin_state()
    torch.save(vgg, d / "vgg16-397923af.pth")
    torch.save(lin, d / "vgg.pth")
    save_file({**vgg, **lin}, str(d / "combined.safetensors"))
    return d, vgg, lin


def _images(seed, n=2, h=16, w=16, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, h, w, generator=g, dtype=dtype)


@pytest.fixture(scope="module")
def net64(weight_files):
    d, _, _ = weight_files
    return LPIPSVGG.from_files(d / "vgg16-397923af.pth", d / "vgg.pth").double()


def _same_weights(a: LPIPSVGG, b: LPIPSVGG) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k].double(), sb[k].double()) for k in sa)


def test_lpips_matches_reference_transcription(weight_files, net64):
    d, vgg, lin = weight_files
    x, y = _images(0), _images(1)
    ours = net64(x, y)
    ref = _reference_lpips(x, y, vgg, lin)
    assert ours.shape == (2,)
    torch.testing.assert_close(ours, ref, rtol=1e-7, atol=1e-12)
    assert bool((ours > 0).all())
    torch.testing.assert_close(lpips_vgg(x, y, net=net64, reduction="mean"), ours.mean())
    # the combined safetensors file, and our own state_dict, load the same weights
    assert _same_weights(LPIPSVGG.from_files(weights=d / "combined.safetensors"), net64)
    save_file({k: v.contiguous() for k, v in net64.state_dict().items()}, str(d / "ours.safetensors"))
    assert _same_weights(LPIPSVGG.from_files(weights=d / "ours.safetensors"), net64)


def test_lpips_properties_and_gradient(net64):
    net = net64
    x, y = _images(2, n=1), _images(3, n=1)
    assert float(net(x, x)[0]) == 0.0
    torch.testing.assert_close(net(x, y), net(y, x))
    # closer images score lower
    assert float(net(x, 0.9 * x + 0.1 * y)[0]) < float(net(x, y)[0])
    assert all(not p.requires_grad for p in net.parameters())
    xg = x.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda z: net(z, y), (xg,), fast_mode=True)


def test_lpips_missing_weights_message(tmp_path, monkeypatch):
    monkeypatch.delenv("VOXELTTO_LPIPS_VGG", raising=False)
    monkeypatch.delenv("VOXELTTO_LPIPS_LIN", raising=False)
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    monkeypatch.setattr(Path, "home", staticmethod(lambda: tmp_path))
    if importlib.util.find_spec("lpips") is None:
        with pytest.raises(LPIPSWeightsMissing) as e:
            LPIPSVGG.from_files()
        msg = str(e.value)
        assert "vgg16-397923af.pth" in msg and "download" in msg and str(tmp_path / "hub") in msg
    with pytest.raises(LPIPSWeightsMissing, match="does not exist"):
        LPIPSVGG.from_files(tmp_path / "nope.pth", tmp_path / "nope2.pth")


def test_lpips_env_and_bad_files(weight_files, tmp_path, monkeypatch):
    d, _, _ = weight_files
    monkeypatch.setenv("VOXELTTO_LPIPS_VGG", str(d / "vgg16-397923af.pth"))
    monkeypatch.setenv("VOXELTTO_LPIPS_LIN", str(d / "vgg.pth"))
    x, y = _images(4, n=1, dtype=torch.float32), _images(5, n=1, dtype=torch.float32)
    v = lpips_vgg(x, y)
    assert v.dtype == torch.float32 and v.shape == (1,) and float(v[0]) > 0
    torch.save({"lin0.model.1.weight": torch.zeros(1, 64, 1, 1)}, tmp_path / "partial.pth")
    with pytest.raises(ValueError, match="lin0..lin4"):
        LPIPSVGG.from_files(d / "vgg16-397923af.pth", tmp_path / "partial.pth")
    bad = dict(_fake_lin_state())
    bad["lin2.model.1.weight"] = torch.zeros(1, 3, 1, 1)
    torch.save(bad, tmp_path / "badshape.pth")
    with pytest.raises(ValueError, match="shape"):
        LPIPSVGG.from_files(d / "vgg16-397923af.pth", tmp_path / "badshape.pth")
    with pytest.raises(ValueError, match=r"\(N, 3, H, W\)"):
        lpips_vgg(x[:, :2], y[:, :2])


def test_lpips_parity_with_lpips_package():
    """Only meaningful where the lpips package and the real torchvision VGG16 weights exist."""
    if importlib.util.find_spec("lpips") is None or importlib.util.find_spec("torchvision") is None:
        pytest.skip("lpips / torchvision not installed")
    hub = Path(torch.hub.get_dir()) / "checkpoints" / "vgg16-397923af.pth"
    if not hub.is_file():
        pytest.skip(f"torchvision VGG16 weights not in {hub}")
    import lpips

    ref = lpips.LPIPS(net="vgg", verbose=False)
    net = LPIPSVGG.from_files()
    x, y = _images(6, dtype=torch.float32, h=64, w=64), _images(7, dtype=torch.float32, h=64, w=64)
    torch.testing.assert_close(net(x, y), ref(x, y, normalize=True).flatten(), rtol=1e-4, atol=1e-5)
