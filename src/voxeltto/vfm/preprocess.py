"""Inputs for DA3: image loading, resizing to multiples of 14, ImageNet normalisation, intrinsics
adjustment, and DA3's pose normalisation for camera conditioning.

Resizing follows DA3's ``InputProcessor`` ("upper_bound_resize" by default: long side to
``process_res``, then each side rounded to the nearest multiple of 14; "*_crop" methods
centre-crop down to a multiple instead), with PIL's bicubic (upscaling) or box/area
(downscaling) filters in place of OpenCV's, so pixels may differ from DA3 by interpolation
rounding; the geometry (sizes, intrinsics) is the same.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import Tensor

from .pose_encoding import rigid_inverse

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "load_image", "target_size", "preprocess_images",
           "imagenet_normalize", "imagenet_denormalize", "normalize_extrinsics"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
METHODS = ("upper_bound_resize", "upper_bound_crop", "lower_bound_resize", "lower_bound_crop")


def load_image(src) -> Image.Image:
    """RGB PIL image from a path, a PIL image, an (H, W, 3) uint8 array or a (3, H, W) [0,1] tensor."""
    if isinstance(src, str | Path):
        p = Path(src)
        if not p.is_file():
            raise FileNotFoundError(f"image not found: {p}")
        with Image.open(p) as im:
            return im.convert("RGB")
    if isinstance(src, Image.Image):
        return src.convert("RGB")
    if isinstance(src, Tensor):
        if src.dim() != 3 or src.shape[0] != 3:
            raise ValueError(f"image tensors must be (3, H, W) in [0, 1], got {tuple(src.shape)}")
        arr = (src.detach().clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255.0 + 0.5).astype(np.uint8)
        return Image.fromarray(arr)
    if isinstance(src, np.ndarray):
        if src.ndim != 3 or src.shape[2] not in (3, 4):
            raise ValueError(f"image arrays must be (H, W, 3), got {src.shape}")
        if src.dtype != np.uint8:
            src = (np.clip(src, 0, 1) * 255.0 + 0.5).astype(np.uint8)
        return Image.fromarray(src[..., :3])
    raise ValueError(f"unsupported image type {type(src).__name__}")


def _nearest_multiple(x: int, p: int) -> int:
    down = (x // p) * p
    up = down + p
    return max(p, up if abs(up - x) <= abs(x - down) else down)


def target_size(w: int, h: int, process_res: int = 504, method: str = "upper_bound_resize",
                patch: int = 14) -> tuple[tuple[int, int], tuple[int, int]]:
    """((resized w, h), (final w, h)) as DA3 computes them."""
    if method not in METHODS:
        raise ValueError(f"unknown process_res_method {method!r}; use one of {METHODS}")
    ref = max(w, h) if method.startswith("upper") else min(w, h)
    if ref != process_res:
        s = process_res / float(ref)
        w1, h1 = max(1, int(round(w * s))), max(1, int(round(h * s)))
    else:
        w1, h1 = w, h
    if method.endswith("resize"):
        return (w1, h1), (_nearest_multiple(w1, patch), _nearest_multiple(h1, patch))
    return (w1, h1), (max(patch, (w1 // patch) * patch), max(patch, (h1 // patch) * patch))


def _resize(im: Image.Image, w: int, h: int) -> Image.Image:
    if (w, h) == im.size:
        return im
    up = w > im.size[0] or h > im.size[1]
    return im.resize((w, h), Image.Resampling.BICUBIC if up else Image.Resampling.BOX)


def imagenet_normalize(images: Tensor) -> Tensor:
    """(..., 3, H, W) in [0, 1] -> ImageNet-normalised."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype, device=images.device)[:, None, None]
    std = torch.tensor(IMAGENET_STD, dtype=images.dtype, device=images.device)[:, None, None]
    return (images - mean) / std


def imagenet_denormalize(images: Tensor) -> Tensor:
    mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype, device=images.device)[:, None, None]
    std = torch.tensor(IMAGENET_STD, dtype=images.dtype, device=images.device)[:, None, None]
    return images * std + mean


def preprocess_images(images, intrinsics: Tensor | None = None, process_res: int = 504,
                      method: str = "upper_bound_resize", patch: int = 14):
    """Images (list of paths / PIL / arrays / (3,H,W) tensors, or an (N,3,H,W) tensor in [0,1])
    -> (rgb (N, 3, H, W) in [0, 1], normalised (N, 3, H, W), intrinsics (N, 3, 3) or None).

    Intrinsics (N, 3, 3) in original pixels are rescaled (and shifted by crops) to the output.
    Views of different sizes are centre-cropped to the smallest, as DA3.
    """
    if isinstance(images, Tensor) and images.dim() == 4:
        images = list(images)
    if not len(images):
        raise ValueError("no images given")
    if intrinsics is not None:
        intrinsics = torch.as_tensor(intrinsics, dtype=torch.float64)
        if intrinsics.shape != (len(images), 3, 3):
            raise ValueError(f"intrinsics must be ({len(images)}, 3, 3), got {tuple(intrinsics.shape)}")
    rgbs, Ks = [], []
    for n, src in enumerate(images):
        im = load_image(src)
        w0, h0 = im.size
        (w1, h1), (w2, h2) = target_size(w0, h0, process_res, method, patch)
        im = _resize(im, w1, h1)
        K = None if intrinsics is None else intrinsics[n].clone()
        if K is not None:
            K[0] *= w1 / w0
            K[1] *= h1 / h0
        if method.endswith("resize"):
            im = _resize(im, w2, h2)
            if K is not None:
                K[0] *= w2 / w1
                K[1] *= h2 / h1
        else:
            left, top = (w1 - w2) // 2, (h1 - h2) // 2
            im = im.crop((left, top, left + w2, top + h2))
            if K is not None:
                K[0, 2] -= left
                K[1, 2] -= top
        rgbs.append(torch.from_numpy(np.asarray(im, dtype=np.float32) / 255.0).permute(2, 0, 1))
        Ks.append(K)
    hs, ws = {r.shape[1] for r in rgbs}, {r.shape[2] for r in rgbs}
    if len(hs) > 1 or len(ws) > 1:
        mh, mw = min(hs), min(ws)
        for n, r in enumerate(rgbs):
            top, left = (r.shape[1] - mh) // 2, (r.shape[2] - mw) // 2
            rgbs[n] = r[:, top:top + mh, left:left + mw]
            if Ks[n] is not None:
                Ks[n][0, 2] -= left
                Ks[n][1, 2] -= top
    rgb = torch.stack(rgbs)
    K_out = None if intrinsics is None else torch.stack(Ks).float()
    return rgb, imagenet_normalize(rgb), K_out


def normalize_extrinsics(w2c: Tensor) -> tuple[Tensor, Tensor]:
    """DA3's pose normalisation before the camera encoder: first view = identity, translations
    divided by the median camera distance (clamped >= 0.1).

    w2c: (B, N, 4, 4) -> (normalised (B, N, 4, 4), scale () : the median distance divided by).
    """
    if w2c.dim() != 4 or w2c.shape[-2:] != (4, 4):
        raise ValueError(f"extrinsics must be (B, N, 4, 4), got {tuple(w2c.shape)}")
    out = w2c @ rigid_inverse(w2c[:, :1])
    dist = rigid_inverse(out)[..., :3, 3].norm(dim=-1)
    med = torch.clamp(torch.median(dist), min=1e-1)
    out = out.clone()
    out[..., :3, 3] = out[..., :3, 3] / med
    return out, med
