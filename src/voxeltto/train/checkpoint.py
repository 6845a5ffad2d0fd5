"""Checkpoints: trainable weights as safetensors + a training-state file, written atomically.

The folder layout (``<out_dir>/checkpoints/step_<N>/{weights.safetensors, state.pt, meta.json}`` and a
``latest`` pointer) is stated and read in :mod:`voxeltto.io.checkpoint_dir`.

A checkpoint folder is built under a temporary name and renamed into place only when every file
is written and fsynced, so a kill leaves either the previous checkpoints or the new one, never a
half-written one. ``state.pt`` holds only tensors, numbers, strings and containers and is read
with ``torch.load(weights_only=True)``; nothing is unpickled.
"""

from __future__ import annotations

import json
import os
import random
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from voxeltto.core.errors import CheckpointError
from voxeltto.core.state_dict import compare
from voxeltto.io.atomic import atomic_write_text, owned_name
from voxeltto.io.checkpoint_dir import LATEST, META, STATE, WEIGHTS, latest_checkpoint, list_checkpoints

__all__ = [
    "FORMAT", "Checkpoint", "CheckpointError", "capture_rng", "restore_rng", "save_checkpoint",
    "load_checkpoint", "latest_checkpoint", "list_checkpoints", "prune_checkpoints", "check_compatible",
    "param_shapes", "trainable_state",
]

FORMAT = 1
# the folder layout is read in voxeltto.io.checkpoint_dir (the weights resolver needs it too)


@dataclass
class Checkpoint:
    path: Path
    step: int
    weights: dict[str, torch.Tensor]
    state: dict[str, Any]
    meta: dict[str, Any]


def trainable_state(module: nn.Module) -> dict[str, torch.Tensor]:
    """State dict of ``module`` (its parameters and buffers), detached, contiguous, on the CPU."""
    return {k: v.detach().to("cpu").contiguous() for k, v in module.state_dict().items()}


def param_shapes(state: dict[str, torch.Tensor]) -> dict[str, list[int]]:
    return {k: list(v.shape) for k, v in state.items()}


# -- RNG ----------------------------------------------------------------------------------------
def capture_rng() -> dict[str, Any]:
    """This process's RNG states (torch CPU/CUDA, numpy, python) in weights_only-loadable form."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002 (saving global state)
    out: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": [str(kind), torch.from_numpy(np.asarray(keys, dtype=np.int64)), int(pos), int(has_gauss),
                  float(cached)],
        "python": _py_state_to_lists(random.getstate()),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def restore_rng(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np_state = (kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached)
    np.random.set_state(np_state)  # noqa: NPY002 (restoring global state)
    random.setstate(_py_state_from_lists(state["python"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _py_state_to_lists(st):
    version, internal, gauss = st
    return [int(version), list(internal), gauss]


def _py_state_from_lists(st):
    version, internal, gauss = st
    return (version, tuple(internal), gauss)


# -- writing ------------------------------------------------------------------------------------
def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def save_checkpoint(root: str | Path, step: int, weights: dict[str, torch.Tensor], state: dict[str, Any],
                    meta: dict[str, Any], *, keep_last: int | None = None) -> Path:
    """Write checkpoint ``root/step_<step>`` atomically, point ``latest`` at it, prune old ones."""
    from safetensors.torch import save_file

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    name = f"step_{step:08d}"
    final = root / name
    tmp = root / owned_name(name, "partial")  # a fresh name of ours: nothing to remove first
    tmp.mkdir()
    try:
        save_file({k: v.detach().cpu().contiguous() for k, v in weights.items()}, str(tmp / WEIGHTS),
                  metadata={"format": str(FORMAT), "step": str(step)})
        torch.save({**state, "step": int(step), "format": FORMAT}, tmp / STATE)
        full_meta = {**meta, "format": FORMAT, "step": int(step), "params": param_shapes(weights)}
        (tmp / META).write_text(json.dumps(full_meta, indent=2, default=str))
        for f in (WEIGHTS, STATE, META):
            with open(tmp / f, "rb+") as fh:
                os.fsync(fh.fileno())
        _fsync_dir(tmp)
        if final.exists():  # re-saving the same step (e.g. after a resume): swap the old one out
            old = root / owned_name(name, "old")
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
        _fsync_dir(root)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    atomic_write_text(root / LATEST, name + "\n")
    if keep_last is not None:
        prune_checkpoints(root, keep_last)
    return final


def prune_checkpoints(root: str | Path, keep_last: int) -> list[Path]:
    """Delete all but the newest ``keep_last`` checkpoints; returns the removed folders."""
    if keep_last < 1:
        raise ValueError(f"keep_last must be >= 1, got {keep_last}")
    found = list_checkpoints(root)
    gone = found[:-keep_last]
    for p in gone:
        shutil.rmtree(p, ignore_errors=True)
    return gone


# -- reading ------------------------------------------------------------------------------------
def load_checkpoint(path: str | Path, *, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint folder (or a run's ``checkpoints`` folder: then its latest)."""
    from safetensors.torch import load_file

    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint not found: {path}")
    if path.is_dir() and not (path / META).is_file():
        found = latest_checkpoint(path)
        if found is None:
            raise CheckpointError(f"{path}: no complete checkpoint in this folder")
        path = found
    missing = [f for f in (WEIGHTS, STATE, META) if not (path / f).is_file()]
    if missing:
        raise CheckpointError(f"{path}: incomplete checkpoint, missing {missing}")
    try:
        meta = json.loads((path / META).read_text(encoding="utf-8"))
        step = int(meta["step"])
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path / META}: unreadable ({type(e).__name__}: {e})") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {meta.get('format')!r}, "
                              f"this version reads {FORMAT}")
    try:
        weights = load_file(str(path / WEIGHTS), device=str(map_location))
    except Exception as e:  # safetensors has its own error types
        raise CheckpointError(f"{path / WEIGHTS}: unreadable safetensors ({type(e).__name__}: {e})") from None
    try:
        state = torch.load(path / STATE, map_location=map_location, weights_only=True)
    except Exception as e:
        raise CheckpointError(f"{path / STATE}: unreadable training state "
                              f"({type(e).__name__}: {e})") from None
    return Checkpoint(path, step, weights, state, meta)


def check_compatible(weights: dict[str, torch.Tensor] | dict[str, list[int]], module: nn.Module,
                     *, what: str = "checkpoint") -> None:
    """Raise :class:`CheckpointError` listing missing, unexpected and mis-shaped entries
    (:func:`voxeltto.core.state_dict.compare`)."""
    report = compare(weights, module.state_dict())
    if not report.ok:
        raise CheckpointError(f"{what} does not fit the model (different preset or architecture?): {report}")
