"""Views from a video: evenly spread frames, the sharpest of each interval.

:func:`load_video_views` splits the video's time line into intervals, ``1 / fps`` seconds long
(``fps``) or ``frames`` equal parts of the whole duration (``frames``), and keeps from each
interval the frame with the highest blur score (:func:`sharpness`), so that a frame smeared by a
shaky hand is passed over for a sharp neighbour. Frames stream through one at a time: memory holds
only the best frame of each interval so far, scaled down to at most 1024 px a side. The views get
placeholder cameras (the model predicts real ones) and ``meta["video"]``: the source, and for
every view its frame index, presentation time and score.

The blur score is the variance of the Laplacian of the frame's grey levels (the usual focus
measure: an edge's second derivative falls with blur), taken on the frame downsampled to at most
480 px a side so that it measures the structure that survives into the model's input and not
sensor noise; on a frame and its Gaussian-blurred copies (sigma 1, 2 px at 224 px) it orders
them sharp > 1 > 2 (``tests/test_video.py``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from voxeltto.core.errors import InputError
from voxeltto.io.images import fit_to_size
from voxeltto.io.video import iter_frames, probe_video

from .inputs import placeholder_cameras
from .views import Views

__all__ = ["load_video_views", "sharpness"]

_SCORE_SIDE = 480
_LAPLACE = torch.tensor([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]])[None, None]


def sharpness(rgb: np.ndarray) -> float:
    """Variance of the Laplacian of the grey levels of an (H, W, 3) uint8 frame (downsampled to at
    most 480 px a side first); higher is sharper."""
    g = torch.from_numpy(np.ascontiguousarray(rgb)).float().mean(-1)[None, None] / 255.0
    h, w = g.shape[-2:]
    s = min(1.0, _SCORE_SIDE / max(h, w))
    if s < 1.0:
        g = F.interpolate(g, size=(max(3, round(h * s)), max(3, round(w * s))), mode="area")
    return float(F.conv2d(g, _LAPLACE).var())


_KEEP_SIDE = 1024  # kept frames are scaled down to this longest side (2x DA3's 504 px input)


def _bounded(rgb: np.ndarray) -> np.ndarray:
    """A kept frame, scaled down (area-averaged) to at most :data:`_KEEP_SIDE` px a side, so that
    many selected frames of a 4K video fit in memory; the model scales its input further."""
    h, w = rgb.shape[:2]
    s = _KEEP_SIDE / max(h, w)
    if s >= 1.0:
        return rgb
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float()
    x = F.interpolate(x, size=(round(h * s), round(w * s)), mode="area")
    return x[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def load_video_views(path: str | Path, *, fps: float | None = None, frames: int | None = None,
                     size_policy: str = "auto") -> Views:
    """Views of the sharpest frame of each interval (module docstring); exactly one of ``fps``
    (frames per second of video kept) and ``frames`` (that many, spread over the duration)."""
    path = Path(path)
    if (fps is None) == (frames is None):
        raise InputError("pass one of fps (frames kept per second) and frames (how many in all)",
                         param="frames", value=32)
    if fps is not None and not 0 < fps <= 240:
        raise InputError(f"fps must be in (0, 240] frames per second, got {fps:g}", param="fps")
    if frames is not None and frames < 1:
        raise InputError(f"frames must be >= 1, got {frames}", param="frames")
    info = probe_video(path)
    if frames is not None and info.duration is None:
        raise InputError(f"{path}: the container states no duration to spread {frames} frames over; pass fps",
                         param="fps", value=2)
    step = 1.0 / fps if fps is not None else info.duration / frames
    best: dict[int, tuple[float, int, float, np.ndarray]] = {}  # interval -> (score, index, t, rgb)
    t0 = None
    for i, t, rgb in iter_frames(path):
        t0 = t if t0 is None else t0
        k = int((t - t0) / step + 1e-9)
        if frames is not None:
            k = min(k, frames - 1)
        s = sharpness(rgb)
        if k not in best or s > best[k][0]:
            best[k] = (s, i, t, _bounded(rgb))
    chosen = [best[k] for k in sorted(best)]
    if len(chosen) < 2:
        raise InputError(f"{path}: only {len(chosen)} frame selected (the video is "
                         f"{info.duration or 0:.2f} s long); pass a higher fps or more frames", param="fps")
    names = [f"frame_{i:06d}.png" for _, i, _, _ in chosen]
    imgs = [torch.from_numpy(rgb).permute(2, 0, 1).float() / 255.0 for _, _, _, rgb in chosen]
    out, _ = fit_to_size(imgs, names, size_policy=size_policy)
    cams = placeholder_cameras(len(out), out.shape[-2], out.shape[-1])
    meta = {"source": "video", "has_cameras": False, "skipped": [],
            "video": {"path": str(path), "width": info.width, "height": info.height, "fps": info.fps,
                      "duration_s": info.duration,
                      "selection": (f"the sharpest frame (Laplacian variance) of each {step:.4g} s interval"),
                      "frames": [{"name": n, "index": i, "t": round(t, 6), "sharpness": round(s, 8)}
                                 for n, (s, i, t, _) in zip(names, chosen)]}}
    return Views(out, cams, None, names, meta)
