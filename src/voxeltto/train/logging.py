"""Observability: JSONL metrics, an optional TensorBoard mirror, and validation images.

``metrics.jsonl`` has one JSON object per line: training lines ``{"split": "train", "step", "loss",
"depth", "align", "rgb", "ssim", "lr", "grad_norm", "clips_per_s", "time"}`` and validation lines
``{"split": "val", "step", "loss", "psnr", ...}``. ``step`` counts optimizer steps done. On resume
the file is cut back to the checkpoint's step so the curve has no duplicates.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch

from voxeltto.io.atomic import atomic_path, atomic_write_text

__all__ = ["MetricsLog", "read_metrics", "save_image_grid", "depth_to_rgb", "tensorboard_available"]


def tensorboard_available() -> bool:
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except Exception:
        return False
    return True


def _clean(v: Any) -> Any:
    if isinstance(v, torch.Tensor):
        v = v.item() if v.numel() == 1 else v.tolist()
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


def read_metrics(path: str | Path, split: str | None = None) -> list[dict[str, Any]]:
    path = Path(path)
    if not path.is_file():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if split is None or r.get("split") == split]


class MetricsLog:
    """Appends rows to ``metrics.jsonl`` (flushed every row) and optionally to TensorBoard."""

    def __init__(self, path: str | Path, *, resume_step: int | None = None,
                 tensorboard_dir: str | Path | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if resume_step is None:
            atomic_write_text(self.path, "")
        else:  # drop rows a killed run wrote after its last checkpoint
            keep = [r for r in read_metrics(self.path) if int(r.get("step", 0)) <= resume_step]
            atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in keep))
        self._fh = open(self.path, "a", encoding="utf-8")
        self._tb = None
        if tensorboard_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(tensorboard_dir))

    def write(self, row: dict[str, Any]) -> None:
        row = {k: _clean(v) for k, v in row.items()}
        self._fh.write(json.dumps(row) + "\n")
        self._fh.flush()
        if self._tb is not None:
            split = row.get("split", "train")
            for k, v in row.items():
                if k not in ("split", "step") and isinstance(v, int | float) and not isinstance(v, bool):
                    self._tb.add_scalar(f"{split}/{k}", v, int(row["step"]))

    def close(self) -> None:
        self._fh.close()
        if self._tb is not None:
            self._tb.close()


def depth_to_rgb(depth: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """(N, H, W) depth -> (N, 3, H, W) grey inverse-depth image, normalised per view; invalid black."""
    ok = torch.isfinite(depth) & (depth > 0)
    if valid is not None:
        ok &= valid.bool()
    inv = torch.where(ok, 1.0 / depth.clamp_min(1e-8), torch.zeros_like(depth))
    out = torch.zeros_like(depth)
    for i in range(depth.shape[0]):
        v = inv[i][ok[i]]
        if v.numel():
            lo, hi = v.min(), v.max()
            out[i] = torch.where(ok[i], (inv[i] - lo) / (hi - lo).clamp_min(1e-8), 0.0)
    return out[:, None].expand(-1, 3, -1, -1)


def save_image_grid(path: str | Path, rows: list[torch.Tensor]) -> Path:
    """Write rows of (N, 3, H, W) images in [0, 1] side by side as one PNG (atomically)."""
    from PIL import Image

    tiles = [torch.cat(list(r.detach().float().cpu().clamp(0, 1)), dim=2) for r in rows]  # (3, H, N*W)
    grid = torch.cat(tiles, dim=1)
    arr = (grid.permute(1, 2, 0).numpy() * 255.0 + 0.5).astype("uint8")
    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(arr).save(tmp, format="PNG")
    return path
