"""LPIPS-VGG plumbing on generated weights (and lpips-package parity when it and its weights exist)."""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from voxeltto.metrics import LPIPSVGG, LPIPSWeightsMissing, lpips_vgg
from voxeltto.metrics.lpips import TV_CONV_INDICES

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
    # the trunk is never shipped by the lpips package, so this holds with or without it
    with pytest.raises(LPIPSWeightsMissing) as e:
        LPIPSVGG.from_files()
    msg = str(e.value)
    assert "https://download.pytorch.org/models/vgg16-397923af.pth" in msg
    assert str(tmp_path / "hub" / "checkpoints") in msg and "VOXELTTO_LPIPS_VGG" in msg
    assert "lpips/weights/v0.1/vgg.pth" in msg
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


def _torchvision_stub(vgg_state: dict[str, torch.Tensor]) -> types.ModuleType:
    """A stand-in for ``torchvision`` whose ``models.vgg16().features`` is torchvision's layer
    list (Conv / ReLU(inplace) / MaxPool at the same indices) filled with ``vgg_state``."""
    def vgg16(*args, **kwargs):
        layers = []
        cin = 3
        convs = iter(_CHANNELS)
        for i in range(31):
            if i in _POOLS or i == 30:
                layers.append(torch.nn.MaxPool2d(2, 2))
            elif i in TV_CONV_INDICES:
                c = next(convs)
                conv = torch.nn.Conv2d(cin, c, 3, padding=1)
                conv.weight.data.copy_(vgg_state[f"features.{i}.weight"])
                conv.bias.data.copy_(vgg_state[f"features.{i}.bias"])
                layers.append(conv)
                cin = c
            else:
                layers.append(torch.nn.ReLU(inplace=True))
        return types.SimpleNamespace(features=torch.nn.Sequential(*layers))

    tv = types.ModuleType("torchvision")
    tv.models = types.ModuleType("torchvision.models")
    tv.models.vgg16 = vgg16
    return tv


def test_lpips_parity_with_lpips_package(weight_files, monkeypatch):
    """Parity with the ``lpips`` package's own forward and its real v0.1 linear heads. Without
    torchvision (or its ImageNet VGG16 file) the trunk is the generated one, given to both sides
    through a torchvision stand-in; with both present the real trunk is used."""
    spec = importlib.util.find_spec("lpips")
    if spec is None:
        pytest.skip("the lpips package is not installed")
    lin_file = Path(spec.origin).parent / "weights" / "v0.1" / "vgg.pth"
    d, vgg, _ = weight_files
    hub_vgg = Path(torch.hub.get_dir()) / "checkpoints" / "vgg16-397923af.pth"
    try:
        import torchvision  # noqa: F401

        real_trunk = hub_vgg.is_file()
    except Exception:
        real_trunk = False
    if not real_trunk:
        tv = _torchvision_stub(vgg)
        monkeypatch.setitem(sys.modules, "torchvision", tv)
        monkeypatch.setitem(sys.modules, "torchvision.models", tv.models)
    for name in [m for m in sys.modules if m == "lpips" or m.startswith("lpips.")]:
        monkeypatch.delitem(sys.modules, name)
    try:
        import lpips

        ref = lpips.LPIPS(net="vgg", verbose=False).double()
    finally:
        # do not leave an lpips bound to the stand-in behind for other tests
        for name in [m for m in sys.modules if m == "lpips" or m.startswith("lpips.")]:
            del sys.modules[name]
    ours = LPIPSVGG.from_files(hub_vgg if real_trunk else d / "vgg16-397923af.pth", lin_file).double()
    x, y = _images(6), _images(7)
    want = ref(x, y, normalize=True).flatten()
    assert bool((want > 0).all())
    torch.testing.assert_close(ours(x, y), want, rtol=1e-9, atol=1e-12)


def test_lpips_save_safetensors_round_trip(net64, tmp_path):
    p = net64.save_safetensors(tmp_path / "lpips_vgg.safetensors")
    assert _same_weights(LPIPSVGG.from_files(weights=p), net64)
