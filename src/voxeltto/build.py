"""The one place a :class:`~voxeltto.model.VoxelTTO` is built and its weights are found and loaded.

    model, untrained = build_model("tiny")                          # the bundled demo weights
    model, _ = build_model("da3-base", "hf:depth-anything/DA3-BASE")  # a hub id (huggingface_hub)
    model, _ = build_model("tiny", "runs/head/", overrides=["head.decoder.gaussians_per_voxel=1"])

Weights specs (:func:`resolve_weights`), in the order they are tried:

* ``None``: the preset's bundled file (``assets/weights/<preset>.safetensors``);
* ``"random"``: no weights (a seeded untrained model, for plumbing checks);
* a ``.safetensors`` file: the whole model (keys ``vfm.*`` / ``head.*``), the head alone (a training
  checkpoint's ``weights.safetensors``) or a DA3 checkpoint (the VFM alone);
* a folder: a training run (its newest checkpoint), one training checkpoint, or a DA3 checkpoint
  folder (``config.json`` + ``model.safetensors``);
* ``hf:OWNER/NAME`` (or the bare ``OWNER/NAME``): a DA3 checkpoint on the Hugging Face hub, fetched
  with ``huggingface_hub`` (the ``hub`` extra); offline or without it, a :class:`WeightsError` names
  the download command.

Every load is strict (:func:`voxeltto.core.state_dict.load_strict`): a key that is missing,
unexpected or of the wrong shape fails with the counts and examples, except that a part the file
does not cover at all (no ``vfm.*`` keys, say) stays untrained and is reported to the caller.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch

from voxeltto.core.errors import ConfigError, VoxelTTOWarning, WeightsError
from voxeltto.core.state_dict import load_strict
from voxeltto.io.checkpoint_dir import WEIGHTS, latest_checkpoint
from voxeltto.model import VoxelTTO, VoxelTTOConfig
from voxeltto.vfm import DA3Config
from voxeltto.vfm.checkpoint import download_hint, load_state_dict_file, pickle_message, resolve_checkpoint

__all__ = [
    "BUNDLED_WEIGHTS", "DEFAULT_PRESET", "TINY_NOTE", "available_presets", "build_model", "bundled_weights",
    "check_preset", "check_weights", "load_model_weights", "resolve_weights",
    "weights_hint",
]

BUNDLED_WEIGHTS = Path(__file__).resolve().parent / "assets" / "weights"
DEFAULT_PRESET = "tiny"
HUB_SCHEME = "hf:"

TINY_NOTE = ("note: the bundled 'tiny' weights are a demo model trained on synthetic procedural scenes "
             "(it runs at 112 px); for real photos download a DA3 checkpoint and pass --preset da3-base "
             "--weights checkpoints/da3-base (README, Weights)")

def available_presets() -> dict[str, str]:
    """{preset: "model" | "vfm"}: the assembled-model presets and the bare VFM presets."""
    return {**{n: "vfm" for n in DA3Config.presets()}, **{n: "model" for n in VoxelTTOConfig.presets()}}


def check_preset(preset: str | None) -> None:
    """Refuse an unknown preset (:class:`ConfigError`, listing the known ones)."""
    if preset is None:
        return
    presets = available_presets()
    if preset not in presets:
        raise ConfigError(f"unknown preset {preset!r}; available: {', '.join(sorted(presets)) or '(none)'} "
                          "(see `voxeltto info --preset NAME`)")


def _hub_id(text: str) -> str | None:
    """The hub repository id of a weights spec, or None when it is not one."""
    if text.startswith(HUB_SCHEME):
        return text[len(HUB_SCHEME):]
    p = Path(text).expanduser()
    if text.count("/") == 1 and not text.startswith((".", "/", "~")) and not p.suffix and not p.exists():
        return text
    return None


def check_weights(weights: str | None, preset: str | None) -> None:
    """A weights spec must be an existing file/folder or a hub id (``hf:OWNER/NAME``); checked
    before any work, without fetching anything."""
    if weights is None or weights == "random":
        return
    if not Path(weights).expanduser().exists() and _hub_id(str(weights)) is None:
        raise WeightsError(f"weights not found: {weights}. {weights_hint(preset)}")


def bundled_weights(preset: str) -> Path:
    """Where the weights shipped with the package for ``preset`` live (``<preset>.safetensors``)."""
    return BUNDLED_WEIGHTS / f"{preset}.safetensors"


def resolve_weights(weights: str | Path) -> Path:
    """The file a weights spec (module docstring) points at: a ``.safetensors`` file, or a DA3
    checkpoint folder / downloaded hub snapshot. Raises :class:`WeightsError` saying what to pass."""
    text = str(weights)
    hub = _hub_id(text)
    if hub is not None:
        path, _ = resolve_checkpoint(hub)  # fetches through huggingface_hub (WeightsError when it cannot)
        return path
    p = Path(text).expanduser()
    if not p.exists():
        raise WeightsError(f"weights not found: {weights}. {weights_hint(None)}")
    if p.is_dir() and not (p / WEIGHTS).is_file():  # a run or its checkpoints folder
        for root in (p, p / "checkpoints"):
            found = latest_checkpoint(root)
            if found is not None:
                p = found
                break
    if p.is_dir() and (p / WEIGHTS).is_file():  # one training checkpoint
        p = p / WEIGHTS
    if p.is_dir():
        p, _ = resolve_checkpoint(p)  # a DA3 folder
    return p


def load_model_weights(model: VoxelTTO, weights: str | Path) -> list[str]:
    """Load a weights spec into ``model`` (strict); returns the parts ("VFM", "head") it left
    untrained."""
    from safetensors.torch import load_file

    p = resolve_weights(weights)
    if p.suffix == ".safetensors":
        try:
            sd = load_file(str(p))
        except Exception as e:  # safetensors has its own error types
            raise WeightsError(pickle_message(p) or f"{p}: not a readable safetensors file ({e})") from None
        keys = set(sd)
        if keys and all(k.startswith(("vfm.", "head.")) for k in keys):
            load_strict(model, sd, p, allow_absent_parts=("vfm.", "head."))
            have = {k.split(".", 1)[0] for k in keys}
            return [name for pre, name in (("vfm", "VFM"), ("head", "head")) if pre not in have]
        if keys <= set(model.head.state_dict()):
            load_strict(model.head, sd, p)
            return ["VFM"]
    load_state_dict_file(model.vfm, p, strict=True)
    return ["head"]


def build_model(preset: str | None = None, weights: str | Path | None = None, *,
                overrides: list[str] | tuple[str, ...] = (), seed: int | None = 0,
                vfm_weights: str | Path | None = None, vfm_strict: bool = True,
                device: str | torch.device = "cpu") -> tuple[VoxelTTO, list[str]]:
    """The model of ``preset`` (default ``tiny``) with ``overrides`` applied to its config, seeded
    with ``seed`` before construction (the untrained parts are reproducible; None: the caller
    seeded), ``vfm_weights`` (a DA3 safetensors, training's frozen VFM; ``vfm_strict=False``
    ignores keys the model does not build) loaded first, then ``weights`` (module docstring).

    Returns (model in eval mode on ``device``, the parts left untrained: "VFM" / "head", or
    ["VFM", "head"] for ``weights="random"``). The caller decides how to tell the user."""
    preset = preset or DEFAULT_PRESET
    check_preset(preset)
    if preset not in VoxelTTOConfig.presets():
        raise ConfigError(f"preset {preset!r} is a bare VFM; a VoxelTTO model needs a model preset: "
                          f"{', '.join(VoxelTTOConfig.presets())}")
    check_weights(None if weights is None else str(weights), preset)
    cfg = VoxelTTOConfig.preset(preset)
    if overrides:
        cfg = cfg.override(list(overrides))
    if seed is not None:
        torch.manual_seed(seed)
    model = VoxelTTO(cfg)
    untrained = ["VFM", "head"]
    if vfm_weights is not None:
        rep = load_state_dict_file(model.vfm, Path(vfm_weights), strict=vfm_strict)
        if rep.missing or rep.mismatched:
            raise WeightsError(f"{vfm_weights} does not fit VFM preset {preset!r}: {rep}")
        if rep.unexpected:
            warnings.warn(f"{vfm_weights}: ignoring {len(rep.unexpected)} key(s) the model does not use, "
                          f"e.g. {rep.unexpected[:3]}", VoxelTTOWarning, stacklevel=2)
        untrained = ["head"]
    if weights is None:
        path = bundled_weights(preset)
        if not path.is_file():
            raise WeightsError(f"no bundled weights for preset {preset!r} (expected {path}). "
                               f"{weights_hint(preset)} Or pass --weights random for an untrained "
                               "model (smoke tests only).")
        weights = path
    if str(weights) != "random":
        left = load_model_weights(model, weights)
        untrained = [part for part in left if part in untrained]
    return model.to(device).eval(), untrained


def weights_hint(preset: str | None) -> str:
    """What to pass or download for ``preset``'s weights (one sentence)."""
    hint = download_hint(preset if preset and preset.startswith("da3-") else None)
    return f"Pass --weights FILE_OR_FOLDER or a hub id (hf:OWNER/NAME); {hint}; or omit --weights to use " \
           "the bundled weights."
