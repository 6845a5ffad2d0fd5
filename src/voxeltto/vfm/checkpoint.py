"""Loading official DA3 checkpoints (safetensors only, never pickle).

Accepted sources for :func:`load_da3`:

* a ``model.safetensors`` / ``weights.safetensors`` file (keys with or without the hub prefix
  ``model.``),
* a folder with ``config.json`` + ``model.safetensors`` (the Hugging Face hub layout; the
  config's ``model_name`` picks the preset) or a parity fixture folder (config.json with the
  architecture fields + weights.safetensors),
* a hub id such as ``depth-anything/DA3-BASE`` (needs ``huggingface_hub`` and network access,
  or a warm local cache).

Missing or unusable weights raise :class:`~voxeltto.core.errors.WeightsError` saying what to download
and where to put it.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from voxeltto.core.errors import ConfigError, WeightsError
from voxeltto.core.state_dict import StateDictReport, compare

from .config import HUB_IDS, DA3Config
from .net import DA3Net

__all__ = ["LoadReport", "WeightsError", "load_state_dict_file", "load_da3", "read_safetensors",
           "resolve_checkpoint"]

HUB_PREFIX = "model."
WEIGHT_NAMES = ("model.safetensors", "weights.safetensors")




LoadReport = StateDictReport  # what load_state_dict_file returns


def download_hint(variant: str | None = None, repo: str | None = None) -> str:
    """How to get a checkpoint: of hub ``repo`` when given, else of preset ``variant`` (DA3-BASE
    when neither names one)."""
    hub = repo or HUB_IDS.get(variant or "", "depth-anything/DA3-BASE")
    name = hub.split("/")[-1].lower()
    return (f"download it with `huggingface-cli download {hub} --local-dir checkpoints/{name}` "
            f"(pip install huggingface_hub) and pass that folder (it holds config.json and "
            f"model.safetensors), or pass the path of a model.safetensors file")


def pickle_message(path: str | Path) -> str | None:
    """A message when ``path`` is a PyTorch pickle (.pt/.pth/.bin) rather than safetensors, else None.

    Pickles can run code when loaded, so they are never read; the message says how to convert."""
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError:
        return None
    if head.startswith(b"PK\x03\x04") or head[:1] == b"\x80":
        return (f"{path} is a PyTorch pickle (torch.save), not safetensors; pickles are not accepted "
                "(loading one can run code): convert it once with `python -c \"import torch, "
                "safetensors.torch as s; s.save_file(torch.load('IN', weights_only=True), "
                "'OUT.safetensors')\"` and pass OUT.safetensors")
    return None


def read_safetensors(path: str | Path, dtype: torch.dtype | None = torch.float32) -> dict[str, torch.Tensor]:
    """State dict of a safetensors file with the hub prefix ``model.`` stripped, cast to dtype."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"checkpoint file not found: {path}; {download_hint()}")
    try:
        sd = load_file(str(path))
    except (SafetensorError, OSError) as e:
        msg = pickle_message(path) or f"{path} is not a readable safetensors file: {e}"
        raise WeightsError(msg) from None
    if sd and all(k.startswith(HUB_PREFIX) for k in sd):
        sd = {k[len(HUB_PREFIX):]: v for k, v in sd.items()}
    nested = [k for k in sd if k.startswith(("da3.", "da3_metric."))]
    if nested:
        raise WeightsError(f"{path} is a DA3 *nested* checkpoint (keys 'da3.*'/'da3_metric.*'); "
                           f"use an any-view checkpoint such as DA3-BASE or DA3-GIANT-1.1")
    if dtype is not None:
        sd = {k: v.to(dtype) if v.is_floating_point() else v for k, v in sd.items()}
    return sd


def load_state_dict_file(model: nn.Module, path: str | Path, *, strict: bool = True,
                         dtype: torch.dtype | None = torch.float32) -> LoadReport:
    """Load a safetensors state dict into ``model``; with ``strict`` any mismatch raises."""
    sd = read_safetensors(path, dtype)
    report = compare(sd, model.state_dict())
    if strict and not report.ok:
        raise WeightsError(f"{path} does not match the model: {report}")
    if report.mismatched:
        bad = {m.split(" ")[0] for m in report.mismatched}
        sd = {k: v for k, v in sd.items() if k not in bad}
    model.load_state_dict(sd, strict=False)
    return report


def _config_from_json(path: Path) -> DA3Config:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise WeightsError(f"{path}: unreadable config.json beside the weights ({e})") from None
    if not isinstance(data, dict):
        raise WeightsError(f"{path}: config.json must hold a JSON object")
    if "model_name" in data:  # hub config.json: {"model_name": "da3-base", ...}
        name = data["model_name"]
        if name not in DA3Config.presets():
            raise WeightsError(f"{path}: model_name {name!r} is not an any-view DA3 preset "
                               f"({DA3Config.presets()})")
        return DA3Config.preset(name)
    try:
        return DA3Config.from_dict(data)
    except ConfigError as e:
        raise WeightsError(f"{path}: not a DA3 config.json ({e})") from None


def resolve_checkpoint(source: str | Path,
                       cache_dir: str | Path | None = None) -> tuple[Path, DA3Config | None]:
    """(weights file, config or None) for a file, a folder or a hub id."""
    p = Path(source)
    if p.is_file():
        cfg_path = p.parent / "config.json"
        return p, (_config_from_json(cfg_path) if cfg_path.is_file() else None)
    if p.is_dir():
        for name in WEIGHT_NAMES:
            if (p / name).is_file():
                cfg_path = p / "config.json"
                return p / name, (_config_from_json(cfg_path) if cfg_path.is_file() else None)
        raise WeightsError(f"{p} holds no model.safetensors; {download_hint()}")
    text = str(source)
    if text.count("/") == 1 and not text.startswith((".", "/")):
        try:
            from huggingface_hub import hf_hub_download
        except ImportError:
            raise WeightsError(f"{text!r} looks like a hub id but huggingface_hub is not installed "
                               f"(pip install huggingface_hub); or {download_hint(repo=text)}") from None
        try:
            w = hf_hub_download(text, "model.safetensors", cache_dir=cache_dir)
            c = hf_hub_download(text, "config.json", cache_dir=cache_dir)
        except Exception as e:  # offline, unknown repo, gated ...
            raise WeightsError(f"could not fetch {text} from the hub ({type(e).__name__}: {e}); "
                               f"{download_hint(repo=text)}") from None
        return Path(w), _config_from_json(Path(c))
    raise WeightsError(f"checkpoint {source!r} not found; {download_hint()}")


def load_da3(source: str | Path, cfg: DA3Config | str | None = None, *, strict: bool = True,
             dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu"):
    """Build a :class:`~voxeltto.vfm.DA3Net` and load a checkpoint into it (eval mode, frozen)."""

    weights, found_cfg = resolve_checkpoint(source)
    if isinstance(cfg, str):
        cfg = DA3Config.preset(cfg)
    cfg = cfg or found_cfg
    if cfg is None:
        raise WeightsError(f"{weights}: no config.json beside it; pass cfg='da3-small' (or another "
                           f"preset: {DA3Config.presets()})")
    net = DA3Net(cfg)
    load_state_dict_file(net, weights, strict=strict, dtype=dtype)
    net.requires_grad_(False)
    return net.to(device).eval()
