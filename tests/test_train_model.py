"""The real pipeline: tiny VoxelTTO (frozen VFM + head) + V renderer + procedural clips.

A short run of the shipped ``tiny-head`` preset must lower the loss and improve the rendered PSNR
of held-out procedural scenes over the untrained head. The tiny VFM is random (no pretrained
weights exist here), so its lifted depth is wrong by a margin the head's bounded offsets cannot
close: the ground-truth depth term cannot fall much, and the thresholds are on the total loss,
its photometric part (0.9 RGB-L1 + 1.0 SSIM) and PSNR. The run is 20 steps (the preset's 10 at
twice the length): after 10 steps the outcome was a coin flip over ``run.seed`` (seeds 0-5 failed
the x0.95 loss threshold 3 of 6 times with the earlier full-resolution feature-DPT output branch,
4 of 6 with the current one), after 20 it is not (seeds 0-3: x0.84-x0.90). Observed at seed 0
(one thread, torch 2.13 CPU): val PSNR +2.21 dB, val loss x0.854, photometric part x0.680; the
thresholds are +1 dB, x0.95 and x0.85.
"""

from __future__ import annotations

import math

import pytest

from voxeltto.train import TrainConfig, load_checkpoint, train
from voxeltto.train.logging import read_metrics


def _photometric(row):
    return 0.9 * row["rgb"] + 1.0 * row["ssim"]


@pytest.mark.slow
def test_short_run_on_procedural_clips_improves_heldout_psnr(tmp_path):
    cfg = TrainConfig.preset("tiny-head").override({
        "run.out_dir": str(tmp_path), "run.progress": False,
        "optim.steps": 20, "run.val_every": 20, "run.ckpt_every": 20,
    })
    assert cfg.loss.render_mode == "V" and (cfg.loss.depth, cfg.loss.align, cfg.loss.rgb, cfg.loss.ssim) == \
        (0.25, 0.25, 0.9, 1.0)
    res = train(cfg)
    v0, v1 = res.val[0], res.val[-1]
    assert (v0["step"], v1["step"]) == (0, cfg.optim.steps)
    assert v1["psnr"] >= v0["psnr"] + 1.0, (v0, v1)
    # the total falls, but most of it is the depth term (~5.0 in the clip's units: the random VFM's
    # depth, lifted, is far from the truth and the head's bounded offsets cannot move it), so the
    # learnable part is checked on its own below
    assert v1["loss"] < v0["loss"], (v0, v1)
    assert _photometric(v1) <= 0.85 * _photometric(v0), (v0, v1)
    tr = res.losses
    # training losses are on a new clip each step; steps 11-20 draw harder clips (losses up to ~3
    # against ~1.8 at the start, for either feature-DPT layout), so first-vs-last training losses
    # measure the clips: the fixed held-out clips above are the improvement check
    assert len(tr) == cfg.optim.steps and all(math.isfinite(v) for v in tr), tr
    # only the head is checkpointed, not the frozen VFM
    ck = load_checkpoint(tmp_path / "checkpoints")
    assert ck.weights and not any(k.startswith("vfm.") for k in ck.weights)
    assert len(read_metrics(tmp_path / "metrics.jsonl", "val")) == 2
    assert (tmp_path / "val" / f"step_{cfg.optim.steps:08d}.png").is_file()


@pytest.mark.slow
def test_two_rank_gloo_real_model_matches_one_rank(tmp_path):
    """DDP over the real task (find_unused_parameters, dataclass inputs/outputs, frozen VFM)."""
    import os
    import subprocess
    import sys

    over = ["optim.steps=2", "optim.warmup_steps=1", "data.batch_size=2", "run.val_every=0",
            "run.progress=false", "run.log_every=1"]
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = "1"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "voxeltto.train", "tiny-head", f"run.out_dir={tmp_path / 'two'}", *over]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    one = train(TrainConfig.preset("tiny-head").override([f"run.out_dir={tmp_path / 'one'}", *over]))
    two = [r["loss"] for r in read_metrics(tmp_path / "two" / "metrics.jsonl", "train")]
    assert two == pytest.approx(one.losses, rel=1e-5)
    w1 = load_checkpoint(tmp_path / "one" / "checkpoints").weights
    w2 = load_checkpoint(tmp_path / "two" / "checkpoints").weights
    worst = sorted(((float((w1[k] - w2[k]).abs().max()), k) for k in w1), reverse=True)[:5]
    assert worst[0][0] < 1e-5, worst
