"""The real pipeline: tiny VoxelTTO (frozen VFM + head) + V renderer + procedural clips.

A short run of the shipped ``tiny-head`` preset must lower the loss and improve the rendered PSNR
of held-out procedural scenes over the untrained head. The tiny VFM is random (no pretrained
weights exist here), so its lifted depth is wrong by a margin the head's bounded offsets cannot
close: the ground-truth depth term cannot fall much, and the thresholds are on the total loss,
its photometric part (0.9 RGB-L1 + 1.0 SSIM) and PSNR. Observed on the reference machine:
val PSNR 15.52 -> 17.62 dB, val loss 2.28 -> 2.05, photometric part 1.01 -> 0.79.
"""

from __future__ import annotations

import pytest
import torch

from voxeltto.train import TrainConfig, load_checkpoint, train
from voxeltto.train.logging import read_metrics


@pytest.fixture(autouse=True)
def _one_thread():
    """One torch thread: on a shared, oversubscribed CPU OpenMP spinning makes these runs several
    times slower; restored afterwards."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _photometric(row):
    return 0.9 * row["rgb"] + 1.0 * row["ssim"]


@pytest.mark.slow
def test_short_run_on_procedural_clips_improves_heldout_psnr(tmp_path):
    cfg = TrainConfig.preset("tiny-head").override({"run.out_dir": str(tmp_path), "run.progress": False})
    assert cfg.loss.render_mode == "V" and (cfg.loss.depth, cfg.loss.align, cfg.loss.rgb, cfg.loss.ssim) == \
        (0.25, 0.25, 0.9, 1.0)
    res = train(cfg)
    v0, v1 = res.val[0], res.val[-1]
    assert (v0["step"], v1["step"]) == (0, cfg.optim.steps)
    assert v1["psnr"] >= v0["psnr"] + 1.0, (v0, v1)
    assert v1["loss"] <= 0.95 * v0["loss"], (v0, v1)
    assert _photometric(v1) <= 0.85 * _photometric(v0), (v0, v1)
    tr = res.losses
    assert sum(tr[-3:]) / 3 < sum(tr[:3]) / 3, tr
    # only the head is checkpointed, not the frozen VFM
    ck = load_checkpoint(tmp_path / "checkpoints")
    assert ck.weights and not any(k.startswith("vfm.") for k in ck.weights)
    assert len(read_metrics(tmp_path / "metrics.jsonl", "val")) == 2
    assert (tmp_path / "val" / f"step_{cfg.optim.steps:08d}.png").is_file()
