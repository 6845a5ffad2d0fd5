"""Images, colourised depth and videos written by the CLI (all writes atomic)."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import Tensor

from voxeltto.io.atomic import atomic_path, atomic_write_bytes

__all__ = ["colorize_depth", "png_bytes", "save_png", "to_uint8", "video_encoder", "write_video"]

# Anchor colours of a perceptually ordered map (near = yellow, far = dark purple), interpolated
# piecewise-linearly; our own short table, close in spirit to viridis/magma.
_ANCHORS = np.array([
    [0.99, 0.91, 0.14], [0.48, 0.82, 0.32], [0.13, 0.57, 0.55], [0.23, 0.32, 0.55], [0.27, 0.00, 0.33],
])


def to_uint8(img: Tensor | np.ndarray) -> np.ndarray:
    """(3, H, W) float in [0, 1] (tensor or array) or (H, W, 3) uint8 -> (H, W, 3) uint8."""
    if isinstance(img, Tensor):
        img = img.detach().to("cpu", torch.float32).numpy()
    img = np.asarray(img)
    if img.dtype == np.uint8:
        return img
    if img.ndim == 3 and img.shape[0] in (1, 3) and img.shape[-1] not in (1, 3):
        img = np.moveaxis(img, 0, -1)
    if img.ndim == 3 and img.shape[-1] == 1:
        img = np.repeat(img, 3, axis=-1)
    img = np.nan_to_num(img, nan=0.0, posinf=1.0, neginf=0.0)
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def colorize_depth(depth: Tensor | np.ndarray, valid: Tensor | np.ndarray | None = None,
                   lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) uint8; invalid (non-finite, <= 0 or masked) pixels are black.

    The range is the 2nd-98th percentile of valid pixels unless ``lo``/``hi`` are given.
    """
    d = depth.detach().cpu().double().numpy() if isinstance(depth, Tensor) else np.asarray(depth, float)
    ok = np.isfinite(d) & (d > 0)
    if valid is not None:
        ok &= valid.cpu().numpy().astype(bool) if isinstance(valid, Tensor) else np.asarray(valid, bool)
    out = np.zeros(d.shape + (3,), np.uint8)
    if not ok.any():
        return out
    lo = float(np.percentile(d[ok], 2)) if lo is None else lo
    hi = float(np.percentile(d[ok], 98)) if hi is None else hi
    x = np.clip((np.where(ok, d, lo) - lo) / max(hi - lo, 1e-12), 0.0, 1.0) * (len(_ANCHORS) - 1)
    i = np.minimum(x.astype(int), len(_ANCHORS) - 2)
    f = (x - i)[..., None]
    rgb = _ANCHORS[i] * (1 - f) + _ANCHORS[i + 1] * f
    out[ok] = (rgb[ok] * 255 + 0.5).astype(np.uint8)
    return out


def png_bytes(img: Tensor | np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(to_uint8(img)).save(buf, format="PNG")
    return buf.getvalue()


def save_png(path: str | Path, img: Tensor | np.ndarray) -> Path:
    atomic_write_bytes(path, png_bytes(img))
    return Path(path)


def video_encoder() -> str | None:
    """'ffmpeg' when imageio with imageio-ffmpeg can write MP4 here, else None (GIF fallback)."""
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
        return "ffmpeg"
    except Exception:
        return None


def write_video(path: str | Path, frames, fps: int = 24) -> Path:
    """Frames (T, 3, H, W) float or a list of (H, W, 3) uint8 -> MP4 when an encoder exists, else GIF.

    Returns the path written (``.gif`` replaces ``.mp4`` when falling back).
    """
    frames = [to_uint8(f) for f in frames]
    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    if path.suffix.lower() == ".mp4" and video_encoder() is None:
        path = path.with_suffix(".gif")
    if path.suffix.lower() == ".mp4":
        import imageio.v2 as iio

        # H.264 wants even sizes
        frames = [f[: f.shape[0] // 2 * 2, : f.shape[1] // 2 * 2] for f in frames]
        # the encoder picks its container from the suffix, so the temp file keeps ".mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.mp4")
        try:
            w = iio.get_writer(str(tmp), format="FFMPEG", mode="I", fps=fps, codec="libx264",
                               quality=8, macro_block_size=1)
            try:
                for f in frames:
                    w.append_data(f)
            finally:
                w.close()
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
        return path
    if path.suffix.lower() != ".gif":
        raise ValueError(f"{path}: video must be .mp4 or .gif")
    ims = [Image.fromarray(f) for f in frames]
    with atomic_path(path) as tmp:
        ims[0].save(tmp, format="GIF", save_all=True, append_images=ims[1:],
                    duration=max(1, round(1000 / fps)), loop=0)
    return path
