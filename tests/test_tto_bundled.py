"""The tiny preset's TTO on the bundled weights: unseen procedural rooms at the demo's 56x84,
8 input views, 20 steps. The preset's gradient-initialised, fixed A (``lora_init="gradient"``,
``train_A=False``) lowers the rotation error >= 3x (geometric mean of three rooms) and beats the
random, trained A it replaced (on these rooms 4.67x against 3.49x when written; over 50 rooms
48 reached 3x against 25)."""

from __future__ import annotations

import math

import pytest
import torch

SEEDS = (11, 22, 33)  # not the demo's seeds


@pytest.fixture(scope="module")
def model():
    from voxeltto.build import bundled_weights
    from voxeltto.pipeline import load_backend

    if not bundled_weights("tiny").is_file():
        pytest.fail(f"the tiny preset's bundled weights are missing: {bundled_weights('tiny')}")
    torch.set_num_threads(1)
    return load_backend("tiny", None, "cpu").model


def _factors(model, **override) -> list[float]:
    from voxeltto.data.procedural import make_scene, make_trajectory, render_views
    from voxeltto.tto import run_tto
    from voxeltto.vfm.lora import disable_lora

    cfg = model.cfg.tto.replace(steps=20, progress=False, scale_fit="none", **override)
    out = []
    for seed in SEEDS:
        scene = make_scene(seed, "room")
        views = render_views(scene, make_trajectory(scene, 12, "video", 56, 84, seed=seed))
        inp = views.select([i for i in range(12) if i not in (1, 4, 7, 10)])
        res = run_tto(model.vfm, inp.images, inp.cameras, cfg=cfg)
        disable_lora(model.vfm)
        out.append(res.history[0]["rot_err_deg"] / float(res.final_errors[0].mean()))
    return out


def _gmean(xs):
    return math.exp(sum(math.log(x) for x in xs) / len(xs))


def test_preset_tto_lowers_rotation_error_3x_and_beats_random_trained_a(model):
    tto = model.cfg.tto
    assert (tto.lora_init, tto.train_A, tto.steps) == ("gradient", False, 20)
    new = _factors(model)
    old = _factors(model, lora_init="random", train_A=True, lr=3e-2)
    print("rotation error factors, gradient A:", [f"{f:.2f}" for f in new],
          "random A:", [f"{f:.2f}" for f in old])
    assert _gmean(new) >= 3.0
    assert _gmean(new) > _gmean(old)
