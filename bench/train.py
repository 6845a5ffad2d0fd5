"""Training benchmarks: step cost of the head task (V vs R renderer, gradient checkpointing) and
checkpoint write/read, side by side in one run.

    .venv/bin/python bench/train.py [--threads 1] [--repeats 3] [--size 28]

Prints a markdown table; figures go into the training section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch

from _common import median_time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--size", type=int, default=28, help="image size (multiple of 14)")
    ap.add_argument("--frames", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from voxeltto.data import procedural_views
    from voxeltto.train.checkpoint import load_checkpoint, save_checkpoint, trainable_state
    from voxeltto.train.config import LossConfig, ModelSpec
    from voxeltto.train.losses import head_loss
    from voxeltto.train.task import VoxelTTOTask
    from voxeltto.train.toy import ToyTask, toy_views

    views = procedural_views(5, args.frames, args.size, args.size)
    rows = []

    def step_fn(task, cfg):
        def run():
            task.zero_grad(set_to_none=True)
            pred = task(views)
            loss, _ = head_loss(pred, views.images, views.depths, cfg)
            loss.backward()
        return run

    results = {}
    for mode, ckpt in (("V", False), ("R", False), ("V", True)):
        torch.manual_seed(0)
        cfg = LossConfig(render_mode=mode)
        task = VoxelTTOTask.from_spec(ModelSpec(kind="voxeltto", preset="tiny"), cfg)
        task.set_grad_checkpointing(ckpt)
        task.train()
        t = median_time(step_fn(task, cfg), args.repeats)
        results[(mode, ckpt)] = t
        with torch.no_grad():
            task.eval()
            tv = median_time(lambda task=task: task.model(views.images, views.cameras), args.repeats)
        rows.append((f"tiny head step (fwd+bwd), {mode}{' + grad ckpt' if ckpt else ''}, "
                     f"{args.frames}x{args.size}x{args.size}", t, t / results[("V", False)],
                     f"model fwd alone (no grad) {tv * 1e3:.0f} ms"))

    toy = ToyTask()
    tv_views = toy_views(0, 2, 16, 16)
    cfg = LossConfig()

    def toy_step():
        toy.zero_grad(set_to_none=True)
        loss, _ = head_loss(toy(tv_views), tv_views.images, tv_views.depths, cfg)
        loss.backward()
    t_toy = median_time(toy_step, args.repeats)
    rows.append(("toy task step (fwd+bwd), 2x16x16", t_toy, t_toy / results[("V", False)], ""))

    task = VoxelTTOTask.from_spec(ModelSpec(kind="voxeltto", preset="tiny"), LossConfig())
    w = trainable_state(task.trainable)
    n_par = sum(v.numel() for v in w.values())
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        opt = torch.optim.Adam(task.trainable.parameters())
        for p in task.trainable.parameters():
            p.grad = torch.zeros_like(p)
        opt.step()
        state = {"optimizer": opt.state_dict()}
        k = [0]

        def save():
            k[0] += 1
            save_checkpoint(root, k[0], w, state, {}, keep_last=2)
        t_save = median_time(save, args.repeats)
        t_load = median_time(lambda: load_checkpoint(root), args.repeats)
    rows.append((f"checkpoint write, head {n_par / 1e3:.0f} k params + Adam state (fsync, rename)", t_save,
                 None, ""))
    rows.append(("checkpoint read (safetensors + weights_only state)", t_load, None, ""))

    print(f"torch {torch.__version__}, {args.threads} thread(s), median of {args.repeats} after a warm-up\n")
    print("| case | time | ratio to V step | note |\n|---|---|---|---|")
    for name, t, r, note in rows:
        print(f"| {name} | {t * 1e3:.0f} ms | {'-' if r is None else f'{r:.2f}'} | {note} |")


if __name__ == "__main__":
    main()
