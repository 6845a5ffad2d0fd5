"""The folder layout of training checkpoints (written by :mod:`voxeltto.train.checkpoint`), read by
whoever needs the newest one (training's resume, the weights resolver :mod:`voxeltto.build`).

Layout under ``<out_dir>/checkpoints/``::

    step_00001000/
        weights.safetensors   trainable module only (the head; the frozen VFM is not copied)
        state.pt              optimizer, scheduler, step, RNG states of every rank, data position
        meta.json             format, step, model spec, parameter shapes, world size, config
    latest                    name of the newest complete checkpoint
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["LATEST", "META", "STATE", "WEIGHTS", "is_complete", "latest_checkpoint", "list_checkpoints"]

WEIGHTS, STATE, META, LATEST = "weights.safetensors", "state.pt", "meta.json", "latest"


def is_complete(folder: Path) -> bool:
    """True when ``folder`` holds all three files of a checkpoint."""
    return folder.is_dir() and all((folder / f).is_file() for f in (WEIGHTS, STATE, META))


def list_checkpoints(root: str | Path) -> list[Path]:
    """Complete checkpoint folders (``step_<digits>``) under ``root``, oldest first."""
    root = Path(root)
    if not root.is_dir():
        return []
    out = [p for p in root.iterdir()
           if p.name.startswith("step_") and p.name[5:].isdigit() and is_complete(p)]
    return sorted(out, key=lambda p: int(p.name[5:]))


def latest_checkpoint(root: str | Path) -> Path | None:
    """The newest complete checkpoint under ``root`` (``latest`` if it is valid, else a scan)."""
    root = Path(root)
    ptr = root / LATEST
    if ptr.is_file():
        cand = root / ptr.read_text().strip()
        if is_complete(cand):
            return cand
    found = list_checkpoints(root)
    return found[-1] if found else None
