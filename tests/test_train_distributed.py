"""Scale-out and resume on the toy task: 2-rank gloo torchrun == 1 rank; kill + resume == uninterrupted."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import pytest
import torch

from voxeltto.train import TrainConfig, load_checkpoint, train
from voxeltto.train.logging import read_metrics


def _env():
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    return env


def _overrides(out, steps=4, **extra):
    o = {"run.out_dir": str(out), "optim.steps": steps, "optim.warmup_steps": 1, "run.val_every": 0,
         "run.ckpt_every": 0, "run.log_every": 1, "run.progress": False, "run.resume": "auto",
         "data.batch_size": 4, "data.max_frames": 2}
    o.update(extra)
    return o


def _argv(over):
    return [f"{k}={v}" for k, v in over.items()]


def _train_losses(out):
    rows = read_metrics(out / "metrics.jsonl", "train")
    return {r["step"]: r["loss"] for r in rows}


@pytest.mark.slow
def test_two_rank_gloo_matches_one_rank(tmp_path):
    one, two, acc = tmp_path / "one", tmp_path / "two", tmp_path / "acc"
    r1 = train(TrainConfig.preset("toy").override(_overrides(one)))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "voxeltto.train", "toy", *_argv(_overrides(two))]
    p = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    l1, l2 = _train_losses(one), _train_losses(two)
    assert sorted(l1) == sorted(l2) == [1, 2, 3, 4]
    assert [l1[s] for s in range(1, 5)] == pytest.approx([l2[s] for s in range(1, 5)], rel=1e-5, abs=1e-7)
    assert r1.losses == pytest.approx([l1[s] for s in range(1, 5)], rel=1e-6)
    # the losses moved (a frozen model would match trivially)
    assert abs(l1[4] - l1[1]) > 1e-3
    w1 = load_checkpoint(one / "checkpoints").weights
    w2 = load_checkpoint(two / "checkpoints").weights
    assert load_checkpoint(two / "checkpoints").meta["world_size"] == 2
    for k in w1:
        torch.testing.assert_close(w1[k], w2[k], rtol=1e-4, atol=1e-6)
    # gradient accumulation over 2 micro-batches of the same global batch: same steps too
    train(TrainConfig.preset("toy").override(_overrides(acc, **{"optim.accum_steps": 2})))
    la = _train_losses(acc)
    assert [l1[s] for s in range(1, 5)] == pytest.approx([la[s] for s in range(1, 5)], rel=1e-5, abs=1e-7)


_KILL_SCRIPT = textwrap.dedent("""
    import os, signal, sys
    from voxeltto.train import TrainConfig, train

    def die(step, metrics):
        if step == int(os.environ["DIE_AT"]):
            os.kill(os.getpid(), signal.SIGKILL)  # no cleanup, no final checkpoint

    train(TrainConfig.preset("toy").override(sys.argv[1:]), callbacks=[die])
""")


@pytest.mark.slow
def test_kill_and_resume_matches_uninterrupted(tmp_path):
    full, killed = tmp_path / "full", tmp_path / "killed"
    over = dict(steps=6, **{"run.ckpt_every": 2, "run.keep_last": 2, "run.val_every": 3})
    ref = train(TrainConfig.preset("toy").override(_overrides(full, **over)))
    env = _env()
    env["DIE_AT"] = "3"
    p = subprocess.run([sys.executable, "-c", _KILL_SCRIPT, *_argv(_overrides(killed, **over))], env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == -signal.SIGKILL, p.stderr[-3000:]
    assert load_checkpoint(killed / "checkpoints").step == 2
    assert max(_train_losses(killed)) == 3  # the killed run logged a step past its checkpoint
    res = train(TrainConfig.preset("toy").override(_overrides(killed, **over)))
    assert res.start_step == 2 and len(res.losses) == 4
    lf, lk = _train_losses(full), _train_losses(killed)
    assert sorted(lk) == list(range(1, 7))
    assert [lk[s] for s in range(1, 7)] == pytest.approx([lf[s] for s in range(1, 7)], rel=1e-6, abs=1e-8)
    assert ref.losses[-1] < ref.losses[0]
    wf = load_checkpoint(full / "checkpoints").weights
    wk = load_checkpoint(killed / "checkpoints").weights
    for k in wf:
        # float tolerance only: the killed run used one thread, this process may use several
        torch.testing.assert_close(wf[k], wk[k], rtol=1e-4, atol=1e-7)
    vf = read_metrics(full / "metrics.jsonl", "val")
    vk = read_metrics(killed / "metrics.jsonl", "val")
    assert [v["step"] for v in vk] == [0, 3, 6]
    assert [v["psnr"] for v in vk] == pytest.approx([v["psnr"] for v in vf], rel=1e-6)
    assert sorted(p.name for p in (killed / "checkpoints").iterdir() if p.is_dir()) == \
        ["step_00000004", "step_00000006"]
    assert (killed / "val" / "step_00000006.png").is_file()


def test_cli_check_and_bad_override(tmp_path):
    env = _env()
    kw = dict(env=env, capture_output=True, text=True, timeout=120)
    ok = subprocess.run([sys.executable, "-m", "voxeltto.train", "--check", "toy",
                         f"run.out_dir={tmp_path / 'r'}"], **kw)
    assert ok.returncode == 0 and "config OK" in ok.stdout, ok.stderr
    bad = subprocess.run([sys.executable, "-m", "voxeltto.train", "toy", "optim.lr=-3",
                          f"run.out_dir={tmp_path / 'r'}"], **kw)
    assert bad.returncode == 2 and "optim.lr must be > 0" in bad.stderr
    assert not (tmp_path / "r").exists()


def test_grad_checkpointing_and_cpu_autocast_do_not_change_training(tmp_path):
    """Recomputing activations must give the same steps; bf16 autocast stays off on the CPU."""
    from voxeltto.core.distributed import DistInfo
    from voxeltto.train.loop import Trainer, preflight

    base = _overrides(tmp_path / "a", steps=3, **{"data.batch_size": 2})
    plain = train(TrainConfig.preset("toy").override(base))
    ck = train(TrainConfig.preset("toy").override({**base, "run.out_dir": str(tmp_path / "b"),
                                                   "run.grad_checkpointing": True}))
    assert ck.losses == pytest.approx(plain.losses, rel=1e-6)
    cfg = TrainConfig.preset("toy").override({**base, "run.out_dir": str(tmp_path / "c"), "run.bf16": True})
    trainer = Trainer(preflight(cfg, DistInfo()))
    assert trainer.autocast is False and trainer.task.trainable.grad_checkpointing is False


def test_non_finite_loss_stops_with_the_step(tmp_path):
    from voxeltto.train.toy import ToyTask

    task = ToyTask()
    with torch.no_grad():
        task.trainable.out.bias.fill_(float("nan"))
    with pytest.raises(FloatingPointError, match="non-finite training loss at step 0"):
        train(TrainConfig.preset("toy").override(_overrides(tmp_path, steps=2)), task=task)


def test_background_clip_loading_gives_the_same_steps(tmp_path):
    base = _overrides(tmp_path / "inline", steps=3)
    inline = train(TrainConfig.preset("toy").override(base))
    pre = train(TrainConfig.preset("toy").override({**base, "run.out_dir": str(tmp_path / "pre"),
                                                    "data.workers": 2}))
    assert pre.losses == inline.losses
    with pytest.raises(ValueError, match="data.workers must be >= 0"):
        TrainConfig.preset("toy").override({"data.workers": -1}).check()
