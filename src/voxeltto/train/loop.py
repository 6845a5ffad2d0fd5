"""The training loop: ``train(cfg)`` on one process or under ``torchrun``.

One optimizer step = ``data.batch_size`` clips (the global batch), split evenly over the ranks and,
on each rank, over ``optim.accum_steps`` micro-batches. Each clip's loss is averaged with equal
weight, so the gradient is the mean over the global batch whatever the number of ranks: a 2-rank
run and a 1-rank run with the same global batch take the same steps (up to float summation order).

Randomness. Before each clip's forward pass the torch RNG is seeded from ``(run.seed, step, clip
index in the global batch)``, so stochastic parts (the stochastic-solid renderer, dropout) draw the
same numbers for the same clip on any rank and after any resume. RNG states are still saved in
checkpoints and restored.

Everything that can be checked is checked before the first step (:func:`preflight`): the config,
the device, dataset paths, TensorBoard, the output folder and checkpoint compatibility.
"""

from __future__ import annotations

import contextlib
import time
import warnings
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from voxeltto.core.distributed import (
    DistInfo,
    all_gather_object,
    all_reduce_mean,
    barrier,
    init_distributed,
    shard,
    shutdown_distributed,
)
from voxeltto.core.errors import VoxelTTOWarning
from voxeltto.data.views import Views
from voxeltto.io.outdir import claim_output_dir

from .checkpoint import (
    Checkpoint,
    CheckpointError,
    capture_rng,
    check_compatible,
    latest_checkpoint,
    load_checkpoint,
    restore_rng,
    save_checkpoint,
    trainable_state,
)
from .config import ConfigError, TrainConfig
from .data import ClipRef, ClipSource, build_sources, clip_plan, val_plan
from .logging import MetricsLog, depth_to_rgb, save_image_grid, tensorboard_available
from .losses import TrainPrediction, head_loss
from .schedule import build_optimizer

__all__ = ["TrainResult", "Trainer", "train", "build_task", "preflight"]

StepCallback = Callable[[int, dict[str, float]], None]


@dataclass
class TrainResult:
    out_dir: Path
    start_step: int
    steps: int
    losses: list[float] = field(default_factory=list)         # global loss per step run here
    val: list[dict[str, Any]] = field(default_factory=list)
    last_checkpoint: Path | None = None


def build_task(cfg: TrainConfig) -> nn.Module:
    """The module that is trained: ``forward(views) -> TrainPrediction`` (head mode) with a
    ``trainable`` sub-module holding everything optimized and checkpointed."""
    kind = cfg.model.kind
    if kind == "toy":
        from .toy import ToyTask

        widths = {"toy": 8, "toy-wide": 16}
        if cfg.model.preset not in widths:
            raise ConfigError(f"unknown toy model preset {cfg.model.preset!r}; available: {sorted(widths)}")
        return ToyTask(widths[cfg.model.preset])
    if kind == "voxeltto":
        from .task import VoxelTTOTask

        return VoxelTTOTask.from_spec(cfg.model, cfg.loss, cfg.data.target_views)
    if kind == "vfm":
        from .vfm_pretrain import VFMTask

        return VFMTask.from_spec(cfg.model, cfg.vfm_loss)
    raise ConfigError(f"unknown model.kind {kind!r}")


def _seed_for(seed: int, step: int, index: int) -> int:
    return (int(seed) * 2_654_435_761 + int(step) * 40_503 + int(index) * 9_973 + 1) % (2**63 - 1)


@dataclass
class _Prepared:
    info: DistInfo
    cfg: TrainConfig
    task: nn.Module
    sources: list[ClipSource]
    resume: Checkpoint | None
    out_dir: Path
    own_run: bool = False  # out_dir is an earlier run folder of voxeltto train


def preflight(cfg: TrainConfig, info: DistInfo, task: nn.Module | None = None) -> _Prepared:
    """Validate everything before training; raise ConfigError / CheckpointError with clear text."""
    cfg.check(info.world_size)
    if cfg.run.tensorboard and not tensorboard_available():
        raise ConfigError("run.tensorboard is true but the tensorboard package is not installed "
                          "(pip install tensorboard, or set run.tensorboard=false)")
    out_dir = Path(cfg.run.out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"run.out_dir {out_dir} exists and is not a folder")
    sources = build_sources(cfg.data)
    for key in ("vfm_weights", "init"):  # before building a possibly large model
        f = getattr(cfg.model, key)
        if f and not Path(f).is_file():
            raise ConfigError(f"model.{key}: no weights file at {f}")
    torch.manual_seed(cfg.run.seed)  # identical initial weights on every rank
    task = task if task is not None else build_task(cfg)
    if not hasattr(task, "trainable") or not isinstance(task.trainable, nn.Module):
        raise ConfigError(f"{type(task).__name__} has no 'trainable' sub-module")
    if cfg.run.grad_checkpointing:
        if not hasattr(task, "set_grad_checkpointing"):
            raise ConfigError(f"run.grad_checkpointing: {type(task).__name__} does not support it")
        task.set_grad_checkpointing(True)
    resume = None
    ck_root = out_dir / "checkpoints"
    if cfg.run.resume == "auto":
        found = latest_checkpoint(ck_root)
        resume = load_checkpoint(found) if found is not None else None
    elif cfg.run.resume != "none":
        resume = load_checkpoint(cfg.run.resume)
    if resume is not None:
        check_compatible(resume.weights, task.trainable, what=f"checkpoint {resume.path}")
        saved_kind = resume.meta.get("model", {}).get("kind")
        if saved_kind is not None and saved_kind != cfg.model.kind:
            raise CheckpointError(f"checkpoint {resume.path} is for model.kind {saved_kind!r}, "
                                  f"the config trains {cfg.model.kind!r}")
        if resume.step > cfg.optim.steps:
            raise CheckpointError(f"checkpoint {resume.path} is at step {resume.step}, past optim.steps="
                                  f"{cfg.optim.steps}")
        changed = _config_changes(resume.meta.get("config", {}), cfg.to_dict())
        if changed and info.is_main:
            warnings.warn(f"resuming {resume.path} with a changed config ({', '.join(changed[:8])}); the "
                          f"run will not match an uninterrupted one", VoxelTTOWarning, stacklevel=2)
    elif cfg.model.init:
        from safetensors.torch import load_file

        p = Path(cfg.model.init)
        if not p.is_file():
            raise ConfigError(f"model.init: no weights file at {p}")
        try:
            w = load_file(str(p))
        except Exception as e:
            raise CheckpointError(f"model.init {p}: unreadable safetensors "
                                  f"({type(e).__name__}: {e})") from None
        check_compatible(w, task.trainable, what=f"model.init {p}")
        task.trainable.load_state_dict(w)
    own = False
    if info.is_main:  # missing, empty or this command's own run folder; nothing created yet
        own = claim_output_dir(out_dir, command="train", what="run.out_dir", check_only=True)
    return _Prepared(info, cfg, task, sources, resume, out_dir, own)


def _config_changes(old: dict, new: dict, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ (``run.*`` bookkeeping such as out_dir/resume ignored)."""
    out = []
    for k in sorted(set(old) | set(new)):
        key = f"{prefix}{k}"
        if key in ("run.out_dir", "run.resume", "run.progress", "run.tensorboard"):
            continue
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _config_changes(a, b, key + ".")
        elif a != b:
            out.append(key)
    return out


class Trainer:
    """Holds the model, optimizer and data of one run; :meth:`fit` runs it to ``optim.steps``."""

    def __init__(self, prep: _Prepared):
        self.p = prep
        cfg, info = prep.cfg, prep.info
        self.cfg, self.info = cfg, info
        self.task = prep.task.to(info.device)
        self.model: nn.Module = self.task
        if info.enabled:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [info.device.index] if info.device.type == "cuda" else None
            unused = bool(getattr(self.task, "find_unused_parameters", False))
            self.model = DDP(self.task, device_ids=ids, find_unused_parameters=unused)
        self.params = [p for p in self.task.trainable.parameters() if p.requires_grad]
        self.opt, self.sched = build_optimizer(self.params, cfg.optim)
        self.step = 0
        if prep.resume is not None:
            self._load(prep.resume)
        self.autocast = info.device.type == "cuda" and cfg.run.bf16
        self._pool = ThreadPoolExecutor(cfg.data.workers, thread_name_prefix="clips") \
            if cfg.data.workers > 0 else None
        self._pending: dict[int, list[Future]] = {}

    # -- state -----------------------------------------------------------------------------------
    def _load(self, ck: Checkpoint) -> None:
        self.task.trainable.load_state_dict({k: v.to(self.info.device) for k, v in ck.weights.items()})
        self.opt.load_state_dict(ck.state["optimizer"])
        self.sched.load_state_dict(ck.state["scheduler"])
        self.step = int(ck.state["step"])
        rngs = ck.state.get("rng", [])
        if len(rngs) == self.info.world_size:
            restore_rng(rngs[self.info.rank])

    def save(self) -> Path | None:
        rngs = all_gather_object(capture_rng(), self.info)
        path = None
        if self.info.is_main:
            data = {"next_step": self.step, "clips_seen": self.step * self.cfg.data.batch_size,
                    "seed": self.cfg.data.seed}
            state = {"optimizer": self.opt.state_dict(), "scheduler": self.sched.state_dict(),
                     "rng": rngs, "data": data}
            meta = {"model": self.cfg.model.to_dict(), "mode": self.cfg.mode,
                    "world_size": self.info.world_size, "config": self.cfg.to_dict()}
            path = save_checkpoint(self.p.out_dir / "checkpoints", self.step,
                                   trainable_state(self.task.trainable), state, meta,
                                   keep_last=self.cfg.run.keep_last)
        barrier(self.info)
        return path

    # -- one clip --------------------------------------------------------------------------------
    def _autocast(self):
        if self.autocast:
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _load_clip(self, ref: ClipRef) -> Views:
        d = self.cfg.data
        return self.p.sources[ref.source].clip(ref.seed, ref.n_frames, d.height, d.width)

    def _local_refs(self, step: int) -> list[ClipRef]:
        return shard(clip_plan(self.cfg.data, step), self.info.rank, self.info.world_size)

    def _step_views(self, step: int) -> list[Views]:
        """This rank's clips of ``step``; with ``data.workers`` > 0 they were loaded in background
        threads during the previous step, and the next step's loading starts now. The clips depend
        only on (data.seed, step), so prefetching changes nothing but the wall time."""
        if self._pool is None:
            return [self._load_clip(r) for r in self._local_refs(step)]
        futs = self._pending.pop(step, None)
        if futs is None:
            futs = [self._pool.submit(self._load_clip, r) for r in self._local_refs(step)]
        self._pending.clear()
        if step + 1 < self.cfg.optim.steps:
            nxt = self._local_refs(step + 1)
            self._pending[step + 1] = [self._pool.submit(self._load_clip, r) for r in nxt]
        return [f.result() for f in futs]

    def _clip_loss(self, model: nn.Module, ref: ClipRef, step: int, views: Views | None = None
                   ) -> tuple[torch.Tensor, dict[str, torch.Tensor], Any, Any]:
        views = (self._load_clip(ref) if views is None else views).to(self.info.device)
        torch.manual_seed(_seed_for(self.cfg.run.seed, step, ref.index))
        with self._autocast():
            pred = model(views)
        if isinstance(pred, TrainPrediction):
            loss, parts = head_loss(pred, views.images, views.depths, self.cfg.loss)
        else:  # tasks with their own loss (VFM mode) return (loss, parts)
            loss, parts = pred
        return loss, parts, pred, views

    # -- validation ------------------------------------------------------------------------------
    @torch.no_grad()
    def validate(self, log: MetricsLog | None) -> dict[str, Any] | None:
        if self.cfg.data.val_clips == 0:
            return None
        row: dict[str, Any] | None = None
        if self.info.is_main:
            from voxeltto.metrics.image import psnr

            was = self.task.training
            self.task.eval()
            rng = torch.get_rng_state()
            losses, psnrs, tgt_psnrs, grids = [], [], [], []
            part_sums: dict[str, float] = {}
            for ref in val_plan(self.cfg.data):
                loss, parts, pred, views = self._clip_loss(self.task, ref, -1)
                losses.append(float(loss))
                for k, v in parts.items():
                    part_sums[k] = part_sums.get(k, 0.0) + float(v)
                if isinstance(pred, TrainPrediction):
                    psnrs.append(float(psnr(pred.rgb.float(), views.images, reduction="mean")))
                    split = getattr(self.task, "split", None)
                    tgt = split(len(views))[1] if split is not None else []
                    if tgt:  # the held-out views alone: novel-view quality
                        tgt_psnrs.append(float(psnr(pred.rgb[tgt].float(), views.images[tgt],
                                                    reduction="mean")))
                    dep = depth_to_rgb(pred.depth.float(), pred.valid_mask())
                    grids += [views.images, pred.rgb.float(), dep]
            torch.set_rng_state(rng)
            self.task.train(was)
            row = {"split": "val", "step": self.step, "loss": sum(losses) / len(losses),
                   **{k: v / len(losses) for k, v in sorted(part_sums.items())}}
            if psnrs:
                row["psnr"] = sum(psnrs) / len(psnrs)
                save_image_grid(self.p.out_dir / "val" / f"step_{self.step:08d}.png", grids)
            if tgt_psnrs:
                row["psnr_target"] = sum(tgt_psnrs) / len(tgt_psnrs)
            if log is not None:
                log.write(row)
        barrier(self.info)
        return row

    # -- training --------------------------------------------------------------------------------
    def train_step(self) -> dict[str, float]:
        cfg, info = self.cfg, self.info
        accum = cfg.optim.accum_steps
        local = self._local_refs(self.step)
        local_views = self._step_views(self.step)
        per_micro = len(local) // accum
        self.model.train()
        self.opt.zero_grad(set_to_none=True)
        tot = torch.zeros((), device=info.device)
        part_sums: dict[str, torch.Tensor] = {}
        for j in range(accum):
            chunk = list(zip(local, local_views))[j * per_micro:(j + 1) * per_micro]
            sync = j == accum - 1
            ctx = self.model.no_sync() if (info.enabled and not sync) else contextlib.nullcontext()
            with ctx:
                micro = torch.zeros((), device=info.device)
                for ref, views in chunk:
                    loss, parts, _, _ = self._clip_loss(self.model, ref, self.step, views)
                    micro = micro + loss.float()
                    for k, v in parts.items():
                        part_sums[k] = part_sums.get(k, 0.0) + v.float()
                (micro / len(local)).backward()
            tot = tot + micro.detach()
        keys = sorted(part_sums)
        vec = torch.stack([tot] + [part_sums[k] for k in keys]) / len(local)
        vec = all_reduce_mean(vec, info)
        if not bool(torch.isfinite(vec[0])):
            raise FloatingPointError(f"non-finite training loss at step {self.step}: {vec[0].item()}")
        if cfg.optim.grad_clip > 0:
            gn = torch.nn.utils.clip_grad_norm_(self.params, cfg.optim.grad_clip)
        else:
            norms = [p.grad.norm() for p in self.params if p.grad is not None]
            gn = torch.linalg.vector_norm(torch.stack(norms)) if norms else torch.zeros(())
        lr = self.opt.param_groups[0]["lr"]
        self.opt.step()
        self.sched.step()
        self.step += 1
        out = {"loss": float(vec[0]), "lr": float(lr), "grad_norm": float(gn)}
        out.update({k: float(v) for k, v in zip(keys, vec[1:])})
        return out

    def fit(self, callbacks: list[StepCallback] | None = None) -> TrainResult:
        cfg, info = self.cfg, self.info
        start = self.step
        res = TrainResult(self.p.out_dir, start, cfg.optim.steps)
        log = None
        if info.is_main:
            claim_output_dir(self.p.out_dir, command="train", what="run.out_dir")
            cfg.save(self.p.out_dir / "config.yaml")
            tb = self.p.out_dir / "tensorboard" if cfg.run.tensorboard else None
            log = MetricsLog(self.p.out_dir / "metrics.jsonl",
                             resume_step=start if self.p.resume is not None else None, tensorboard_dir=tb)
        bar = None
        if info.is_main and cfg.run.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.optim.steps, initial=start, desc="train", dynamic_ncols=True)
        try:
            if cfg.run.val_every and start == 0:
                v = self.validate(log)
                if v:
                    res.val.append(v)
            while self.step < cfg.optim.steps:
                t0 = time.perf_counter()
                m = self.train_step()
                dt = time.perf_counter() - t0
                m["clips_per_s"] = cfg.data.batch_size / max(dt, 1e-9)
                res.losses.append(m["loss"])
                if log is not None and (self.step % cfg.run.log_every == 0 or self.step == cfg.optim.steps
                                        or self.step == start + 1):
                    log.write({"split": "train", "step": self.step, **m, "time": time.time()})
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{m['loss']:.4f}", lr=f"{m['lr']:.2e}",
                                    clips_s=f"{m['clips_per_s']:.2f}")
                done = self.step == cfg.optim.steps
                if cfg.run.val_every and (self.step % cfg.run.val_every == 0 or done):
                    v = self.validate(log)
                    if v:
                        res.val.append(v)
                if (cfg.run.ckpt_every and self.step % cfg.run.ckpt_every == 0) or done:
                    res.last_checkpoint = self.save()
                for cb in callbacks or []:
                    cb(self.step, m)
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=True)
                self._pool, self._pending = None, {}
            if bar is not None:
                bar.close()
            if log is not None:
                log.close()
        return res


def train(cfg: TrainConfig, *, callbacks: list[StepCallback] | None = None,
          task: nn.Module | None = None) -> TrainResult:
    """Run (or resume) the training described by ``cfg``; under ``torchrun`` on every rank."""
    info = init_distributed(cfg.run.device)
    try:
        err: Exception | None = None
        try:
            prep = preflight(cfg, info, task)
        except Exception as e:  # tell the other ranks, so nobody waits for a rank that gave up
            err = e
        failed = [r for r, bad in enumerate(all_gather_object(err is not None, info)) if bad]
        if err is not None:
            raise err
        if failed:
            raise RuntimeError(f"training preflight failed on rank(s) {failed}; see their error output")
        trainer = Trainer(prep)
        return trainer.fit(callbacks)
    finally:
        shutdown_distributed(info)
