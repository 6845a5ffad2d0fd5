"""The paper's ablations as training overrides + evaluation settings, run with the existing trainer.

    base = TrainConfig.preset("paper")
    opts = EvalOptions(dataset="scannetpp", root="data/scannetpp", settings="tto")
    run_ablation("voxel_size", base, opts, "runs/ablations")

Studies (:func:`ablation_variants`):

* ``gaussians_per_voxel``: ``head.decoder.gaussians_per_voxel`` = 1, 2, 4 (model overrides, used
  for training and for building the evaluated model);
* ``renderer``: the training renderer (``loss.render_mode`` V / R) x the evaluation renderer
  (V / R): four variants, two trainings;
* ``voxel_size``: ``head.voxel.voxel_size`` = 0.0015, 0.002, 0.003, 0.005 (the paper's values, in
  the head's normalised units; pass others for small test models);
* ``depth_loss``: the full loss vs ``loss.depth=0`` (the rendered-depth L1 term off; the VFM depth
  alignment term stays, so only ground-truth depth supervision is removed). Under the ``paper``
  protocol the variant is the paper's "w/o L_depth": ``loss.depth=0`` and ``loss.align=0``, since
  the paper's L_depth is both terms (§ Training Details, Eq. training_loss: L_depth =
  lambda_l1d L_depth^l1 + lambda_align L_depth^align).

Each distinct training (model overrides + training overrides) runs once under
``<out>/train/<name>`` (resumable: an existing final checkpoint is reused by the trainer's
``run.resume=auto``); each variant is evaluated with :func:`voxeltto.eval.runner.run_eval` into
``<out>/eval/<variant>``. ``ablation.json`` / ``ablation.csv`` / ``ablation.md`` hold one row per
variant x setting x protocol.
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from voxeltto.build import build_model
from voxeltto.core.errors import CheckpointError, ConfigError
from voxeltto.io.atomic import atomic_write_text
from voxeltto.io.outdir import claim_output_dir
from voxeltto.pipeline import VoxelTTOBackend
from voxeltto.train import latest_checkpoint

from . import tables
from .notes import depth_note
from .options import model_overrides_for
from .protocols import DEPTH_UNITS, parse_settings
from .runner import run_eval

__all__ = [
    "STUDIES",
    "PAPER_VOXEL_SIZES",
    "Variant",
    "ablation_variants",
    "plan_trainings",
    "train_config_for",
    "backend_from_checkpoint",
    "run_ablation",
]

STUDIES = ("gaussians_per_voxel", "renderer", "voxel_size", "depth_loss")
PAPER_VOXEL_SIZES = (0.0015, 0.002, 0.003, 0.005)


@dataclass
class Variant:
    """One ablation row: ``model_overrides`` (VoxelTTOConfig, e.g. ``head.voxel.voxel_size=0.003``)
    apply to training and evaluation alike; ``train_overrides`` (TrainConfig, e.g. ``loss.depth=0``)
    to training only; ``eval_renderer`` is the renderer at evaluation."""

    name: str
    model_overrides: list[str] = field(default_factory=list)
    train_overrides: list[str] = field(default_factory=list)
    eval_renderer: str = "V"

    def training_key(self) -> str:
        """Variants with equal keys share one training."""
        text = "\n".join(sorted(self.model_overrides)) + "\n--\n" + "\n".join(sorted(self.train_overrides))
        return hashlib.sha1(text.encode()).hexdigest()[:10]


def ablation_variants(
    study: str,
    *,
    voxel_sizes: tuple[float, ...] | list[float] = PAPER_VOXEL_SIZES,
    gaussians_per_voxel: tuple[int, ...] = (1, 2, 4),
    protocol: str = "default",
) -> list[Variant]:
    """The variants of ``study`` (see the module docstring); ``protocol`` ``paper`` makes the
    depth-loss variant drop both depth terms (L1 to ground truth and the alignment to the VFM)."""
    if study == "gaussians_per_voxel":
        return [
            Variant(
                f"{n} Gaussian{'s' if n > 1 else ''}/voxel", [f"head.decoder.gaussians_per_voxel={int(n)}"]
            )
            for n in gaussians_per_voxel
        ]
    if study == "renderer":
        return [
            Variant(f"train {t} / infer {i}", [], [f"loss.render_mode={t}"], i) for t in "VR" for i in "VR"
        ]
    if study == "voxel_size":
        return [Variant(f"voxel {float(s):g}", [f"head.voxel.voxel_size={float(s)!r}"]) for s in voxel_sizes]
    if study == "depth_loss":
        if protocol == "paper":
            return [Variant("full loss"), Variant("no depth loss", [], ["loss.depth=0.0", "loss.align=0.0"])]
        return [Variant("full loss"), Variant("no depth loss", [], ["loss.depth=0.0"])]
    raise ConfigError(f"unknown ablation study {study!r}; known: {', '.join(STUDIES)}")


def plan_trainings(variants: list[Variant]) -> dict[str, list[Variant]]:
    """{training key: variants evaluated from that training}, in first-seen order."""
    out: dict[str, list[Variant]] = {}
    for v in variants:
        out.setdefault(v.training_key(), []).append(v)
    return out


def train_config_for(base, variant: Variant, out_dir: str | Path):
    """``base`` (a :class:`voxeltto.train.TrainConfig`) with the variant's overrides, its model
    overrides appended to ``model.overrides`` and ``run.out_dir`` = ``out_dir``."""
    cfg = base.override(list(variant.train_overrides)) if variant.train_overrides else base.replace()
    model = cfg.model.replace(overrides=list(cfg.model.overrides) + list(variant.model_overrides))
    return cfg.replace(model=model, run=cfg.run.replace(out_dir=str(out_dir)))


def backend_from_checkpoint(cfg, checkpoint: str | Path, device: str = "cpu"):
    """The evaluated model of a head training: the config's model (preset + overrides), the frozen
    VFM as training had it (``model.vfm_weights``, or the same seeded random initialisation), the
    head from ``checkpoint`` (a checkpoint folder or its ``weights.safetensors``)."""
    # the trainer seeds the same way before building the model
    model, untrained = build_model(cfg.model.preset, checkpoint, overrides=cfg.model.overrides,
                                   seed=cfg.run.seed, vfm_weights=cfg.model.vfm_weights or None,
                                   device=device)
    if "head" in untrained:
        raise CheckpointError(f"{checkpoint} holds no head weights")
    return VoxelTTOBackend(model, device)


def _final_checkpoint(out_dir: Path) -> Path:

    ck = latest_checkpoint(out_dir / "checkpoints")
    if ck is None:
        raise ValueError(f"training in {out_dir} left no checkpoint")
    return Path(ck)


def run_ablation(
    study: str,
    base,
    eval_options,
    out_dir: str | Path,
    *,
    variants: list[Variant] | None = None,
    train_fn: Callable | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train and evaluate every variant of ``study`` (or the given ``variants``).

    base: the :class:`~voxeltto.train.TrainConfig` every variant starts from; eval_options: an
    :class:`~voxeltto.eval.options.EvalOptions` (its preset/weights/renderer/method are set per
    variant; figures and the sweep are off per variant). ``train_fn`` defaults to
    :func:`voxeltto.train.train`. Returns the ``ablation.json`` content.
    """
    if train_fn is None:
        from voxeltto.train import train as train_fn
    variants = variants if variants is not None else ablation_variants(
        study, protocol=getattr(eval_options, "protocol", "default"))
    if not variants:
        raise ConfigError("no ablation variants")
    if len({v.name for v in variants}) != len(variants):
        raise ConfigError("ablation variant names must be distinct")
    eval_options.validate()
    out = Path(out_dir)
    claim_output_dir(out, command="eval --ablation")  # new, empty or an earlier ablation folder (resumable)
    rows: list[dict] = []
    trainings: dict[str, Any] = {}
    evals: dict[str, str] = {}
    for key, group in plan_trainings(variants).items():
        tdir = out / "train" / key
        cfg = train_config_for(base, group[0], tdir)
        if progress:
            print(f"ablation {study}: training {key} for {[v.name for v in group]}", file=sys.stderr)
        train_fn(cfg)
        ckpt = _final_checkpoint(tdir)
        trainings[key] = {
            "variants": [v.name for v in group],
            "checkpoint": str(ckpt),
            "model_overrides": list(cfg.model.overrides),
            "train_overrides": list(group[0].train_overrides),
        }
        for v in group:
            edir = out / "eval" / _safe(v.name)
            evals[v.name] = str(edir)
            rows += [dict(r, variant=v.name, training=key, eval_renderer=v.eval_renderer)
                     for r in _evaluate_variant(v, cfg, ckpt, eval_options, edir, progress)]
    result = {"study": study, "variants": [dataclasses.asdict(v) for v in variants], "trainings": trainings,
              "evals": evals, "rows": rows}
    tables.write_json(out / "ablation.json", result)
    tables.write_csv(out / "ablation.csv", rows)
    atomic_write_text(out / "ablation.md", _ablation_md(study, rows, eval_options, out, variants))
    return result


def _evaluate_variant(v: Variant, cfg, ckpt: Path, eval_options, edir: Path, progress: bool) -> list[dict]:
    """Evaluate one variant's trained checkpoint into ``edir``; its aggregate rows."""

    # the evaluated model: the training's model plus, under the paper protocol, the paper's TTO
    # route and size (eval.options.model_overrides_for; training does not use them)
    eval_cfg = cfg.replace(model=cfg.model.replace(
        overrides=list(cfg.model.overrides) + model_overrides_for(
            dataclasses.replace(eval_options, model_overrides=[]))))
    backend = backend_from_checkpoint(eval_cfg, ckpt, eval_options.device)
    opts = dataclasses.replace(
        eval_options,
        preset=cfg.model.preset,
        weights=str(ckpt),
        model_overrides=list(cfg.model.overrides),
        renderer=v.eval_renderer,  # run_eval adds the protocol's own overrides to these
        method=v.name,
        figures=False,
        sweep=None,
        progress=progress,
    )
    run_eval(opts, edir, backend=backend)
    return tables.load_aggregate(edir / "aggregate.json")


def _ablation_md(study: str, rows: list[dict], eval_options, out: Path, variants: list[Variant]) -> str:

    o = eval_options
    return tables.markdown_tables(
        rows,
        title=f"Ablation: {study}",
        depth_unit=_unit(o.dataset),
        depth_scale_note=depth_note(parse_settings(o.settings, o.tto_steps, o.protocol), o.depth_scale,
                                    _unit(o.dataset), "umeyama"),
        lpips_note=_lpips_note(out, variants),
    )


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)


def _unit(dataset: str) -> str:

    return DEPTH_UNITS.get(dataset, (1.0, "gt units"))[1]


def _lpips_note(out: Path, variants: list[Variant]) -> str | None:
    import json

    p = out / "eval" / _safe(variants[0].name) / "eval.json"
    lp = json.loads(p.read_text())["lpips"]
    return None if lp["available"] else (lp["reason"] or "").splitlines()[0]
