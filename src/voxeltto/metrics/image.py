"""Image metrics: PSNR and SSIM (skimage-exact, differentiable, usable as a training loss).

Images are (N, 3, H, W) float in [0, 1] (any channel count works). Every function returns one
value per image, (N,), unless ``reduction`` asks for a mean or a map.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["psnr", "ssim", "ssim_loss", "gaussian_window_1d", "rgb_metrics"]


def _check_pair(name: str, x: Tensor, y: Tensor) -> None:
    for n, t in (("prediction", x), ("target", y)):
        if not isinstance(t, Tensor):
            raise ValueError(f"{name}: {n} must be a torch.Tensor, got {type(t).__name__}")
        if t.dim() != 4:
            raise ValueError(f"{name}: {n} must be (N, C, H, W), got shape {tuple(t.shape)}")
    if x.shape != y.shape:
        raise ValueError(f"{name}: prediction {tuple(x.shape)} and target {tuple(y.shape)} differ in shape")


def _reduce(v: Tensor, reduction: str) -> Tensor:
    if reduction == "none":
        return v
    if reduction == "mean":
        return v.mean()
    raise ValueError(f"reduction must be 'none' or 'mean', got {reduction!r}")


def psnr(pred: Tensor, target: Tensor, *, data_range: float = 1.0, mask: Tensor | None = None,
         clip: bool = True, reduction: str = "none") -> Tensor:
    """Peak signal-to-noise ratio in dB, from the per-image MSE (as the feed-forward 3DGS papers).

    pred, target: (N, C, H, W); mask: optional (N, H, W) bool, only those pixels count.
    ``clip`` clamps the prediction to [0, data_range] first. Identical images give +inf.
    Returns (N,) (``reduction="none"``) or the mean over images.
    """
    _check_pair("psnr", pred, target)
    if clip:
        pred = pred.clamp(0.0, data_range)
    se = (pred - target) ** 2
    if mask is None:
        mse = se.flatten(1).mean(1)
    else:
        if mask.shape != (pred.shape[0],) + pred.shape[2:]:
            raise ValueError(f"psnr: mask must be (N, H, W) = {(pred.shape[0],) + tuple(pred.shape[2:])}, "
                             f"got {tuple(mask.shape)}")
        m = mask[:, None].to(se.dtype).expand_as(se)
        count = m.flatten(1).sum(1)
        if bool((count == 0).any()):
            raise ValueError("psnr: an image has an empty mask")
        mse = (se * m).flatten(1).sum(1) / count
    return _reduce(10.0 * torch.log10(data_range**2 / mse), reduction)


def gaussian_window_1d(sigma: float = 1.5, truncate: float = 3.5, *, dtype=torch.float64,
                       device=None) -> Tensor:
    """Normalised 1D Gaussian taps of radius ``int(truncate * sigma + 0.5)``, as scipy.ndimage.

    sigma 1.5, truncate 3.5 (skimage's SSIM defaults) give the 11-tap window.
    """
    radius = int(truncate * sigma + 0.5)
    x = torch.arange(-radius, radius + 1, dtype=torch.float64)
    w = torch.exp(-0.5 * (x / sigma) ** 2)
    return (w / w.sum()).to(dtype=dtype, device=device)


def _blur_valid(x: Tensor, w: Tensor) -> Tensor:
    """Separable 'valid' Gaussian filter of (B, C, H, W) with taps w (k,)."""
    c = x.shape[1]
    k = w.numel()
    wx = w.view(1, 1, 1, k).expand(c, 1, 1, k)
    wy = w.view(1, 1, k, 1).expand(c, 1, k, 1)
    return F.conv2d(F.conv2d(x, wx, groups=c), wy, groups=c)


def ssim(pred: Tensor, target: Tensor, *, data_range: float = 1.0, sigma: float = 1.5,
         truncate: float = 3.5, k1: float = 0.01, k2: float = 0.03, reduction: str = "none") -> Tensor:
    """Structural similarity with a Gaussian window, numerically as skimage.

    Matches ``skimage.metrics.structural_similarity(x, y, gaussian_weights=True, sigma=1.5,
    use_sample_covariance=False, data_range=1, channel_axis=0)`` per image: skimage filters with
    reflect padding and then crops ``radius`` pixels from every side, which is exactly the 'valid'
    convolution used here, so padding never enters. The mean is over channels and valid pixels.

    Differentiable (use :func:`ssim_loss` for 1 - SSIM). pred, target: (N, C, H, W) with
    H, W >= the window size (11 by default). Returns (N,), the mean (``"mean"``), or the
    per-pixel SSIM map (N, C, H - 2r, W - 2r) (``"map"``).
    """
    _check_pair("ssim", pred, target)
    w = gaussian_window_1d(sigma, truncate, dtype=pred.dtype, device=pred.device)
    k = w.numel()
    if pred.shape[-1] < k or pred.shape[-2] < k:
        raise ValueError(f"ssim: images must be at least {k}x{k} pixels for the {k}-tap window, "
                         f"got {pred.shape[-2]}x{pred.shape[-1]}")
    n, c = pred.shape[:2]
    # One batched blur of the five moments.
    stack = torch.cat([pred, target, pred * pred, target * target, pred * target], dim=1)
    mu_x, mu_y, e_xx, e_yy, e_xy = _blur_valid(stack, w).split(c, dim=1)
    var_x = e_xx - mu_x * mu_x
    var_y = e_yy - mu_y * mu_y
    cov = e_xy - mu_x * mu_y
    c1 = (k1 * data_range) ** 2
    c2 = (k2 * data_range) ** 2
    num = (2 * mu_x * mu_y + c1) * (2 * cov + c2)
    s_map = num / ((mu_x * mu_x + mu_y * mu_y + c1) * (var_x + var_y + c2))
    if reduction == "map":
        return s_map
    return _reduce(s_map.flatten(1).mean(1), reduction)


def ssim_loss(pred: Tensor, target: Tensor, **kwargs) -> Tensor:
    """1 - mean SSIM over the batch (a scalar training loss); kwargs as :func:`ssim`."""
    return 1.0 - ssim(pred, target, reduction="mean", **kwargs)



def rgb_metrics(pred: Tensor, target: Tensor, *, lpips_net=None, mask: Tensor | None = None) -> dict:
    """Per-image ``psnr``, ``ssim`` and (when ``lpips_net`` is given, e.g. a loaded
    :class:`~voxeltto.metrics.lpips.LPIPSVGG`) ``lpips`` as lists of floats, plus their means
    under ``mean``. ``mask`` (N, H, W) applies to PSNR only (SSIM and LPIPS see whole images, as
    in the papers). No gradients are kept."""
    with torch.no_grad():
        out = {"psnr": psnr(pred, target, mask=mask).tolist(),
               "ssim": ssim(pred.clamp(0, 1), target).tolist()}
        if lpips_net is not None:
            out["lpips"] = lpips_net(pred.clamp(0, 1), target).tolist()
    out["mean"] = {k: sum(v) / len(v) for k, v in out.items()}
    return out
