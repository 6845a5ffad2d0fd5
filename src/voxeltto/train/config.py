"""Training configs: one :class:`TrainConfig` tree with named presets.

Presets (``TrainConfig.preset(name)``, also written to ``configs/<name>.yaml``):

* ``paper``: the paper's head recipe. Adam, lr 3e-6, 2 K linear warm-up, cosine to 1e-8 over
  30 K iterations, clips of 3-16 frames at 224x448 from four training datasets mixed with equal
  weights (DL3DV, ScanNet++, ARKitScenes, Infinigen: the training readers in ``voxeltto.data``),
  loss 0.25 depth-L1 + 0.25 VFM-depth alignment + 0.9 RGB-L1 + 1.0 SSIM, V renderer (median depth
  by 12 bisection steps).
* ``tiny-head``: the same loss on procedural clips with the tiny VoxelTTO model (random, untrained
  VFM unless ``model.vfm_weights`` is set), 28x28 images, 10 steps at lr 1e-2, for CPU smoke
  runs and the convergence test.
* ``toy``: a few-thousand-parameter stand-in model (:mod:`voxeltto.train.toy`) that needs no
  VFM, head or renderer; used by the distributed/resume tests.
* ``vfm-tiny``: the separate VFM-from-scratch mode (:mod:`voxeltto.train.vfm_pretrain`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from voxeltto.core.config import Config, ConfigError, register_preset
from voxeltto.render import RenderMode

__all__ = [
    "ConfigError", "LossConfig", "OptimConfig", "DatasetSpec", "DataConfig", "ModelSpec", "RunConfig",
    "TrainConfig", "VFMLossConfig",
]


@dataclass
class LossConfig(Config):
    """Weights of the four head losses (see :func:`voxeltto.train.losses.head_loss`)."""

    depth: float = 0.25
    """Rendered depth vs ground-truth depth, L1."""
    align: float = 0.25
    """Rendered depth vs the frozen VFM's depth after per-view alignment, L1."""
    rgb: float = 0.9
    """Rendered RGB vs the image, L1."""
    ssim: float = 1.0
    """1 - SSIM(rendered RGB, image)"""
    align_mode: Literal["scale", "scale_shift", "none"] = "scale"
    """How the VFM's depth is fitted per view onto the rendered depth for ``align`` (least squares, no
    gradient): "scale" (s d), "scale_shift" (s d + b) or "none" (as it is)."""
    render_mode: RenderMode = "V"
    """Training renderer: "V" (stochastic-solid volume rendering, median depth) or "R" (3DGS rasterization,
    normalised expected depth)."""
    median_bisect: int = 0
    """V's median depth: that many fixed bisection steps and one interpolation (the paper's "fixed number
    of bisection iterations", § Stochastic Solid Volume Rendering; configs/paper.yaml: 12, the count is not
    stated); 0: Newton-bisection to convergence."""
    depth_norm: Literal["none", "mean"] = "none"
    """"none": depth L1s in the clip's units (the paper's form); "mean": both depth terms divided by the
    clip's mean valid ground-truth depth, so clips of metres and of tens of metres weigh alike."""


@dataclass
class VFMLossConfig(Config):
    """Weights of the VFM-from-scratch losses (see :mod:`voxeltto.train.vfm_pretrain`)."""

    depth: float = 1.0
    """Scale-invariant log-depth L1 vs ground truth."""
    depth_grad: float = 0.5
    """L1 of the log-depth x/y gradients (sharp edges)"""
    camera: float = 1.0
    """L1 on the DA3 pose encoding (translation, quaternion, fov)"""
    ray: float = 0.5
    """L1 on per-pixel ray directions derived from predicted cameras."""
    cond_prob: float = 0.0
    """Share of clips run with the true cameras given (camera encoder)"""


@dataclass
class OptimConfig(Config):
    lr: float = 3e-6
    """Peak learning rate, reached at the end of the warm-up (> 0)."""
    min_lr: float = 1e-8
    """Learning rate the cosine decays to, reached at the last step (0 <= min_lr <= lr)."""
    warmup_steps: int = 2000
    """Optimizer steps of linear warm-up: step i (0-based) uses lr (i + 1) / warmup_steps (0: none)."""
    steps: int = 30000
    """Total optimizer steps (cosine reaches min_lr here)"""
    betas: tuple[float, float] = (0.9, 0.999)
    """Adam's (beta1, beta2), each in [0, 1)."""
    eps: float = 1e-8
    """Adam's epsilon."""
    weight_decay: float = 0.0
    """Decoupled weight decay: > 0 uses AdamW (0: plain Adam, no decay)."""
    grad_clip: float = 1.0
    """Max global grad norm; <= 0 disables clipping."""
    accum_steps: int = 1
    """Micro-batches per optimizer step (per rank)"""


@dataclass
class DatasetSpec(Config):
    """One training source. ``procedural``: generated scenes (no path); ``views``: a folder of
    ``*.safetensors`` files written by :meth:`voxeltto.data.views.Views.save`, one scene each;
    ``toy``: the toy task's images. Other kinds are read through ``voxeltto.data`` readers.
    ``scenes``: procedural only, the scene kinds to draw from (default all: room, object,
    outdoor, picked by the clip seed); ``style``: procedural only, ``flat`` or ``shaded`` (shadows,
    highlights, exposure changes: :mod:`voxeltto.data.procedural`)."""

    kind: str = "procedural"
    """"procedural", "views", "toy" or a reader registered in :mod:`voxeltto.data.datasets` (e.g. "dl3dv")."""
    path: str | None = None
    """The dataset folder, needed by every kind but procedural and toy; procedural: an optional disk cache
    folder (None: no cache)."""
    weight: float = 1.0
    """Relative share of this source's clips in the mix (> 0)."""
    scenes: list[str] | None = None
    """Procedural only: the scene kinds drawn, a subset of "room", "object", "outdoor" (None: all three)."""
    style: str = "flat"
    """Procedural only: "flat" or "shaded" (see the class docstring)."""


@dataclass
class DataConfig(Config):
    datasets: list[DatasetSpec] = field(default_factory=lambda: [DatasetSpec()])
    """The training sources, each clip's drawn by their weights."""
    batch_size: int = 1
    """Clips per optimizer step, over all ranks and micro-batches."""
    min_frames: int = 3
    """Fewest frames per clip; a clip's count is uniform in [min_frames, max_frames]."""
    max_frames: int = 16
    """Most frames per clip."""
    height: int = 224
    """Clip image height in pixels (>= 16)."""
    width: int = 448
    """Clip image width in pixels (>= 16)."""
    val_clips: int = 2
    """Held-out clips (distinct seeds) for validation."""
    val_frames: int = 4
    """Frames per validation clip."""
    seed: int = 0
    """Seed of the clip plan: step s's clips depend only on (seed, s); the validation clips' seeds too."""
    workers: int = 0
    """Background threads loading the next step's clips (0: inline)"""
    target_views: int = 0
    """Head mode: views per clip held out of the model's input and rendered for the loss (novel-view
    supervision); 0: none."""


@dataclass
class ModelSpec(Config):
    """Which model is trained. ``kind``: ``voxeltto`` (frozen VFM + trainable head) or ``toy``.
    ``preset`` names the model preset; ``init`` an optional safetensors file of head weights;
    ``vfm_weights`` an optional safetensors file for the frozen VFM. ``vfm_input``: how the head
    gets its depth in head mode, ``cameras`` (the VFM conditioned on the clip's cameras) or
    ``unposed`` (the VFM without them, its depth scale fitted to the cameras: the posed
    inference path, see :meth:`voxeltto.model.VoxelTTO.forward`)."""

    kind: Literal["voxeltto", "toy", "vfm"] = "voxeltto"
    """"voxeltto" (frozen VFM + trainable head), "toy" (:mod:`voxeltto.train.toy`) or "vfm" (a small VFM
    trained from scratch, ``mode: vfm``)."""
    preset: str = "tiny"
    """Model preset: a VoxelTTO preset (voxeltto), "toy" or "toy-wide" (toy), "tiny" or "da3-small" (vfm)."""
    overrides: list[str] = field(default_factory=list)
    """Dotted overrides of the preset's config (VoxelTTOConfig; DA3Config for vfm), e.g. "head.unet.blocks=2";
    toy ignores them."""
    init: str | None = None
    """Safetensors of the trainable part's weights that a fresh run starts from (ignored when resuming; None:
    the random initialisation)."""
    vfm_weights: str | None = None
    """voxeltto only: safetensors of the frozen VFM's weights (None: the VFM stays random)."""
    vfm_input: Literal["cameras", "unposed"] = "cameras"
    """voxeltto only: "cameras" or "unposed" (see the class docstring)."""


@dataclass
class RunConfig(Config):
    out_dir: str = "runs/train"
    """The run folder: config.yaml, metrics.jsonl, checkpoints/, val/ and tensorboard/."""
    seed: int = 0
    """Seed of the initial weights and, with the step and clip index, of each clip's forward pass."""
    device: str = "auto"
    """Auto | cpu | cuda."""
    bf16: bool = True
    """Bf16 autocast, only ever enabled on CUDA."""
    grad_checkpointing: bool = False
    """Recompute the trained model's activations in backward to save memory (the task must support it)."""
    log_every: int = 10
    """Write the training metrics every this many steps, and at the first and the last (>= 1)."""
    val_every: int = 1000
    """Validation renders (PNG) + PSNR; 0 disables."""
    ckpt_every: int = 1000
    """0: only the final checkpoint."""
    keep_last: int = 3
    """Checkpoints kept; older ones are deleted (>= 1)."""
    resume: str = "auto"
    """Auto (latest in out_dir if any) | none | path to a checkpoint dir."""
    tensorboard: bool = False
    """Also log to TensorBoard, under out_dir/tensorboard (needs the tensorboard package)."""
    progress: bool = True
    """Tqdm bar on the main rank."""


@dataclass
class TrainConfig(Config):
    mode: Literal["head", "vfm"] = "head"
    """"head": train model.kind voxeltto or toy with ``loss``; "vfm": train a VFM from scratch (model.kind
    vfm) with ``vfm_loss``."""
    model: ModelSpec = field(default_factory=ModelSpec)
    """The model that is trained."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Loss weights of head mode."""
    vfm_loss: VFMLossConfig = field(default_factory=VFMLossConfig)
    """Loss weights of VFM mode."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Optimizer and learning-rate schedule."""
    data: DataConfig = field(default_factory=DataConfig)
    """Training and validation clips."""
    run: RunConfig = field(default_factory=RunConfig)
    """Output folder, device, logging, validation and checkpoints."""

    def check(self, world_size: int = 1) -> TrainConfig:
        """Raise :class:`ConfigError` naming every problem a config has (before anything runs)."""
        errs: list[str] = [f"{k} must be a finite number, got {v}" for k, v in _non_finite(self)]
        o, d, r, lo = self.optim, self.data, self.run, self.loss
        if not o.lr > 0:
            errs.append(f"optim.lr must be > 0, got {o.lr}")
        if not 0 <= o.min_lr <= o.lr:
            errs.append(f"optim.min_lr must be in [0, optim.lr={o.lr}], got {o.min_lr}")
        if o.steps <= 0:
            errs.append(f"optim.steps must be > 0, got {o.steps}")
        if not 0 <= o.warmup_steps <= o.steps:
            errs.append(f"optim.warmup_steps must be in [0, optim.steps={o.steps}], got {o.warmup_steps}")
        if o.accum_steps < 1:
            errs.append(f"optim.accum_steps must be >= 1, got {o.accum_steps}")
        if not all(0 <= b < 1 for b in o.betas):
            errs.append(f"optim.betas must be in [0, 1), got {list(o.betas)}")
        if o.weight_decay < 0:
            errs.append(f"optim.weight_decay must be >= 0, got {o.weight_decay}")
        if d.batch_size < 1:
            errs.append(f"data.batch_size must be >= 1, got {d.batch_size}")
        elif o.accum_steps >= 1 and d.batch_size % (world_size * o.accum_steps):
            errs.append(
                f"data.batch_size={d.batch_size} must be divisible by world_size x optim.accum_steps = "
                f"{world_size} x {o.accum_steps} so every rank and micro-batch gets the same number of clips")
        if not 1 <= d.min_frames <= d.max_frames:
            errs.append(f"need 1 <= data.min_frames <= data.max_frames, got {d.min_frames}, {d.max_frames}")
        if d.height < 16 or d.width < 16:
            errs.append(f"data.height/width must be >= 16 pixels (SSIM window), got {d.height}x{d.width}")
        if d.workers < 0:
            errs.append(f"data.workers must be >= 0, got {d.workers}")
        if d.val_clips < 0 or d.val_frames < 1:
            errs.append(f"data.val_clips must be >= 0 and data.val_frames >= 1, got {d.val_clips}, "
                        f"{d.val_frames}")
        if d.target_views < 0:
            errs.append(f"data.target_views must be >= 0, got {d.target_views}")
        elif d.target_views and d.min_frames - d.target_views < 2:
            errs.append(f"data.target_views={d.target_views} must leave >= 2 context views in the "
                        f"smallest clip (data.min_frames={d.min_frames})")
        if not d.datasets:
            errs.append("data.datasets is empty: name at least one source")
        for i, ds in enumerate(d.datasets):
            if not ds.weight > 0:
                errs.append(f"data.datasets[{i}].weight must be > 0, got {ds.weight}")
            if ds.kind not in ("procedural", "toy") and not ds.path:
                errs.append(f"data.datasets[{i}] (kind {ds.kind!r}) needs a path")
        for name in ("depth", "align", "rgb", "ssim"):
            if getattr(lo, name) < 0:
                errs.append(f"loss.{name} weight must be >= 0, got {getattr(lo, name)}")
        if self.mode == "head" and lo.depth + lo.align + lo.rgb + lo.ssim <= 0:
            errs.append("all loss weights are 0: nothing to train")
        if self.mode == "vfm" and self.model.kind != "vfm":
            errs.append(f"mode 'vfm' trains model.kind 'vfm', got {self.model.kind!r}")
        if self.mode == "head" and self.model.kind == "vfm":
            errs.append("model.kind 'vfm' needs mode: vfm")
        if r.device not in ("auto", "cpu", "cuda"):
            errs.append(f"run.device must be auto, cpu or cuda, got {r.device!r}")
        for name in ("log_every", "val_every", "ckpt_every"):
            if getattr(r, name) < 0:
                errs.append(f"run.{name} must be >= 0, got {getattr(r, name)}")
        if r.log_every == 0:
            errs.append("run.log_every must be >= 1")
        if r.keep_last < 1:
            errs.append(f"run.keep_last must be >= 1, got {r.keep_last}")
        if not r.out_dir:
            errs.append("run.out_dir is empty")
        if errs:
            raise ConfigError("invalid training config:\n  - " + "\n  - ".join(errs))
        return self


def _non_finite(x, where: str = "") -> list[tuple[str, float]]:
    """(dotted key, value) of every NaN / infinite float in a config tree (``optim.lr=inf`` would
    otherwise fail as a FloatingPointError at the first step)."""
    import math

    if isinstance(x, float):
        return [] if math.isfinite(x) else [(where, x)]
    if dataclasses.is_dataclass(x):
        return [e for f in dataclasses.fields(x)
                for e in _non_finite(getattr(x, f.name), f"{where}.{f.name}" if where else f.name)]
    if isinstance(x, list | tuple):
        return [e for i, v in enumerate(x) for e in _non_finite(v, f"{where}[{i}]")]
    if isinstance(x, dict):
        return [e for k, v in x.items() for e in _non_finite(v, f"{where}.{k}")]
    return []


@register_preset("paper")
def _paper() -> TrainConfig:
    datasets = [DatasetSpec(kind=k, path=f"data/{k}", weight=1.0)
                for k in ("dl3dv", "scannetpp", "arkitscenes", "infinigen")]
    return TrainConfig(
        # the paper trains the head on the unconstrained VFM: no camera tokens; the head lifts its
        # depth with its predicted cameras, aligned to the clip's (docs/paper_fidelity.md)
        model=ModelSpec(kind="voxeltto", preset="da3-giant",
                        vfm_weights="checkpoints/da3-giant-1.1/model.safetensors", vfm_input="unposed"),
        optim=OptimConfig(lr=3e-6, min_lr=1e-8, warmup_steps=2000, steps=30000),
        loss=LossConfig(median_bisect=12),  # "a fixed number of bisection iterations" (no count given)
        data=DataConfig(datasets=datasets, batch_size=8, min_frames=3, max_frames=16, height=224,
                        width=448, workers=4),
        run=RunConfig(out_dir="runs/paper", log_every=20, val_every=1000, ckpt_every=1000, keep_last=3),
    )


def _smoke(name: str, kind: str, data: DataConfig, *, min_lr: float, every: int, **run) -> TrainConfig:
    """A 10-step preset that checks the training plumbing in seconds: model ``kind`` at its ``tiny`` /
    ``toy`` preset, lr 1e-2 with 2 warm-up steps, validation and a checkpoint every ``every`` steps."""
    return TrainConfig(
        model=ModelSpec(kind=kind, preset="tiny" if kind == "voxeltto" else kind),
        optim=OptimConfig(lr=1e-2, min_lr=min_lr, warmup_steps=2, steps=10),
        data=data,
        run=RunConfig(out_dir=f"runs/{name}", log_every=1, val_every=every, ckpt_every=every, keep_last=2,
                      **run),
    )


@register_preset("tiny-head")
def _tiny_head() -> TrainConfig:
    return _smoke("tiny-head", "voxeltto", DataConfig(
        datasets=[DatasetSpec(kind="procedural")], batch_size=1, min_frames=2, max_frames=2, height=28,
        width=28, val_clips=2, val_frames=2), min_lr=1e-5, every=10)


@register_preset("toy")
def _toy() -> TrainConfig:
    return _smoke("toy", "toy", DataConfig(
        datasets=[DatasetSpec(kind="toy")], batch_size=4, min_frames=1, max_frames=3, height=16, width=16,
        val_clips=1, val_frames=2), min_lr=1e-4, every=5, progress=False)


@register_preset("vfm-tiny")
def _vfm_tiny() -> TrainConfig:
    return TrainConfig(
        mode="vfm",
        model=ModelSpec(kind="vfm", preset="tiny"),
        optim=OptimConfig(lr=1e-3, min_lr=1e-5, warmup_steps=20, steps=400),
        data=DataConfig(datasets=[DatasetSpec(kind="procedural")], batch_size=2, min_frames=2,
                        max_frames=4, height=56, width=56, val_clips=2, val_frames=3),
        run=RunConfig(out_dir="runs/vfm-tiny", log_every=10, val_every=100, ckpt_every=100, keep_last=2),
    )
