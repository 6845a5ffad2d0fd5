"""PSNR / SSIM against scikit-image and hand-computed values; SSIM gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from voxeltto.metrics import psnr, ssim, ssim_loss
from voxeltto.metrics.image import gaussian_window_1d

skm = pytest.importorskip("skimage.metrics")


def _pair(seed: int, n=2, h=37, w=45, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    # smooth structure plus noise so SSIM is far from both 0 and 1
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h, dtype=dtype), torch.linspace(0, 1, w, dtype=dtype),
                            indexing="ij")
    amp = torch.rand(n, 3, 1, 1, generator=g, dtype=dtype)
    base = 0.5 + 0.4 * torch.sin(6 * xx + 3 * yy)[None, None] * amp
    a = (base + 0.05 * torch.randn(n, 3, h, w, generator=g, dtype=dtype)).clamp(0, 1)
    b = (base + 0.08 * torch.randn(n, 3, h, w, generator=g, dtype=dtype)).clamp(0, 1)
    return a, b


def _sk_ssim(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    return np.array([
        skm.structural_similarity(x.numpy(), y.numpy(), gaussian_weights=True, sigma=1.5,
                                  use_sample_covariance=False, data_range=1.0, channel_axis=0)
        for x, y in zip(a, b)
    ])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_ssim_matches_skimage(dtype):
    for seed in range(3):
        a, b = _pair(seed, dtype=dtype)
        ours = ssim(a, b).double().numpy()
        ref = _sk_ssim(a, b)
        assert np.all((ref > 0.1) & (ref < 0.95)), ref  # a non-trivial regime
        np.testing.assert_allclose(ours, ref, atol=1e-4 if dtype == torch.float32 else 1e-10)


def test_ssim_matches_skimage_tiny_and_flat():
    # 11x11 is the smallest image: a single valid window; flat images hit the C1/C2 terms only
    g = torch.Generator().manual_seed(5)
    a = torch.rand(1, 3, 11, 11, generator=g, dtype=torch.float64)
    b = torch.rand(1, 3, 11, 11, generator=g, dtype=torch.float64)
    np.testing.assert_allclose(ssim(a, b).numpy(), _sk_ssim(a, b), atol=1e-10)
    # another data range (8-bit values): C1, C2 scale with it
    a8, b8 = a * 255, b * 255
    ref8 = [skm.structural_similarity(x.numpy(), y.numpy(), gaussian_weights=True, sigma=1.5,
                                      use_sample_covariance=False, data_range=255.0, channel_axis=0)
            for x, y in zip(a8, b8)]
    np.testing.assert_allclose(ssim(a8, b8, data_range=255.0).numpy(), ref8, atol=1e-10)
    f1 = torch.full((1, 3, 16, 16), 0.3, dtype=torch.float64)
    f2 = torch.full((1, 3, 16, 16), 0.6, dtype=torch.float64)
    np.testing.assert_allclose(ssim(f1, f2).numpy(), _sk_ssim(f1, f2), atol=1e-12)
    # hand value: flat images -> (2 mu_x mu_y + C1) / (mu_x^2 + mu_y^2 + C1)
    c1 = 1e-4
    assert abs(float(ssim(f1, f2)[0]) - (2 * 0.18 + c1) / (0.09 + 0.36 + c1)) < 1e-12


def test_ssim_window_is_scipy_11_taps():
    w = gaussian_window_1d()
    assert w.numel() == 11
    x = torch.arange(-5, 6, dtype=torch.float64)
    ref = torch.exp(-x**2 / (2 * 1.5**2))
    torch.testing.assert_close(w, ref / ref.sum())


def test_ssim_identity_and_errors():
    a, _ = _pair(1)
    torch.testing.assert_close(ssim(a, a), torch.ones(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="at least 11x11"):
        ssim(a[..., :10, :], a[..., :10, :])
    with pytest.raises(ValueError, match="differ in shape"):
        ssim(a, a[:1])
    with pytest.raises(ValueError, match=r"\(N, C, H, W\)"):
        ssim(a[0], a[0])


def test_ssim_gradcheck_and_loss():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(1, 1, 11, 12, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.rand(1, 1, 11, 12, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: ssim(x, b), (a,), fast_mode=True)
    # as a loss: gradient descent on 1 - SSIM raises SSIM
    x = b.clone().add_(0.3 * torch.randn(b.shape, generator=g, dtype=torch.float64)).requires_grad_(True)
    before = float(ssim(x.detach(), b)[0])
    opt = torch.optim.SGD([x], lr=1.0)
    for _ in range(10):
        opt.zero_grad()
        loss = ssim_loss(x, b)
        loss.backward()
        opt.step()
    assert float(ssim(x.detach(), b)[0]) > before + 0.1


def test_psnr_hand_values_and_skimage():
    t = torch.full((2, 3, 8, 8), 0.5, dtype=torch.float64)
    p = t.clone()
    p[0] += 0.1  # uniform error 0.1 -> 20 dB
    p[1, :, :4] += 0.2  # half the pixels off by 0.2 -> MSE 0.02
    out = psnr(p, t)
    assert abs(float(out[0]) - 20.0) < 1e-9
    assert abs(float(out[1]) - (-10 * math.log10(0.02))) < 1e-9
    a, b = _pair(2)
    ref = [skm.peak_signal_noise_ratio(y.numpy(), x.numpy(), data_range=1.0) for x, y in zip(a, b)]
    np.testing.assert_allclose(psnr(a, b).numpy(), ref, atol=1e-4)
    # mask: only the perturbed half counts -> MSE 0.04
    m = torch.zeros(2, 8, 8, dtype=torch.bool)
    m[:, :4] = True
    assert abs(float(psnr(p, t, mask=m)[1]) - (-10 * math.log10(0.04))) < 1e-9
    assert float(psnr(p, t, reduction="mean")) == pytest.approx(float(out.mean()))
    # clipping: a prediction above 1 is clipped before the error
    assert torch.isinf(psnr(torch.full_like(t, 2.0), torch.ones_like(t))).all()
    with pytest.raises(ValueError, match="empty mask"):
        psnr(p, t, mask=torch.zeros(2, 8, 8, dtype=torch.bool))


def test_rgb_metrics_bundle():
    from voxeltto.metrics import rgb_metrics

    a, b = _pair(4)
    calls = []

    def fake_lpips(x, y):  # any callable (N,3,H,W) x2 -> (N,) works as the LPIPS net
        calls.append(x.shape)
        return (x - y).abs().flatten(1).mean(1)

    out = rgb_metrics(a, b, lpips_net=fake_lpips)
    np.testing.assert_allclose(out["ssim"], _sk_ssim(a, b), atol=1e-10)
    ref_psnr = [skm.peak_signal_noise_ratio(y.numpy(), x.numpy(), data_range=1.0) for x, y in zip(a, b)]
    np.testing.assert_allclose(out["psnr"], ref_psnr, atol=1e-9)
    assert out["mean"]["ssim"] == pytest.approx(sum(out["ssim"]) / 2)
    assert len(out["lpips"]) == 2 and calls == [a.shape]
    assert "lpips" not in rgb_metrics(a, b)
