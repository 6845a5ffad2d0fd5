"""Demo weights (issues 11, 17): the posed-clip share of VFM pre-training, and the bundled ``tiny``
weights (load; on unseen procedural rooms: the issue's targets where reached, regression bounds
where not, better than the same model untrained, and the trained head better than its seeded
initialisation)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from voxeltto.core.cameras import Cameras
from voxeltto.core.geometry import normalize_to_first_camera
from voxeltto.train.config import ModelSpec, VFMLossConfig
from voxeltto.train.toy import toy_views
from voxeltto.train.vfm_pretrain import VFMTask, vfm_losses


def _views():
    v = toy_views(3, 3, 28, 28)
    g = torch.Generator().manual_seed(0)
    w2c = v.cameras.w2c.clone()
    w2c[:, :3, 3] += torch.randn(3, 3, generator=g) * 0.5
    v.cameras = Cameras(w2c, v.cameras.K, 28, 28)
    return v


def _cam_enc_grad(cond_prob: float) -> float:
    torch.manual_seed(0)
    task = VFMTask.from_spec(ModelSpec(kind="vfm", preset="tiny"), VFMLossConfig(cond_prob=cond_prob))
    loss, _ = task(_views())
    loss.backward()
    return sum(float(p.grad.abs().sum()) for p in task.vfm.cam_enc.parameters() if p.grad is not None)


def test_posed_clips_train_the_camera_encoder():
    # unposed clips never use the camera encoder; posed ones (cond_prob) must reach it
    assert _cam_enc_grad(0.0) == 0.0
    assert _cam_enc_grad(1.0) > 0.0


def test_fixed_scale_is_not_refitted():
    """With the true cameras given, the network's scale is fixed by them: a prediction that is right
    only up to scale costs depth loss (log of the scale error), unlike the fitted-scale case."""
    v = _views()
    w2c_n, sim = normalize_to_first_camera(v.cameras.w2c.double())
    depth = (v.depths * float(sim.s))[None]
    cams = Cameras(w2c_n.float(), v.cameras.K, 28, 28)
    pe = cams.to_da3_pose_encoding()[None]
    o, d = cams.resize(8, 8).rays()
    from types import SimpleNamespace

    out = SimpleNamespace(depth=depth / 2.0, pose_enc=pe.clone(), ray=torch.cat([d, o], -1)[None])
    _, fitted = vfm_losses(out, v, VFMLossConfig())
    _, fixed = vfm_losses(out, v, VFMLossConfig(), scale=torch.tensor(2.0))
    _, wrong = vfm_losses(out, v, VFMLossConfig(), scale=torch.tensor(1.0))
    assert float(fitted["depth"]) == pytest.approx(0.0, abs=1e-5)
    assert float(fixed["depth"]) == pytest.approx(0.0, abs=1e-5)
    assert float(wrong["depth"]) == pytest.approx(float(torch.log(torch.tensor(2.0))), rel=1e-4)


# --- the bundled weights ----------------------------------------------------------------------

# Issue 11's targets for the posed (TTO) run on unseen rooms: test-view PSNR >= 24 dB, depth
# AbsRel <= 5 %, TTO lowering the rotation error >= 3x, posed beating unposed; all four are checked
# as the issue states them. Measured with the issue-11 file at the demo's 56x84, 20 TTO steps
# (docs/demo_weights.md, "Demo metrics"; the issue-17 file, trained head, passes the same checks:
# seed 2468 posed 30.85 dB / 0.025 in the demo), seeds 2468 / 97531, trained: posed test PSNR 30.69 /
# 28.54 dB, AbsRel 0.029 / 0.030 (0.069 / 0.065 without the photometric refinement; untrained
# 0.103 / 0.149), rotation error 12.19 -> 1.27 / 12.53 -> 3.85 deg (9.6x / 3.3x; over 30 random
# rooms 25 reach 3x, scripts/tto_rooms.py), unposed test PSNR 18.69 / 10.06 (untrained 15.22 / 4.83).
PSNR_TARGET = 24.0
POSED_OVER_UNPOSED_DB = 3.0
ABSREL_TARGET = 0.05
TTO_FACTOR_TARGET = 3.0
MARGINS_UNPOSED = {"PSNR": 1.5, "SSIM": 0.05}  # trained minus untrained
MARGIN_ABSREL_POSED = 0.02  # untrained minus trained, posed without the refinement
MARGIN_ROT_DEG = 20.0


def _demo_runs(backend, seed: int, size=(42, 56), tto_steps: int = 3) -> dict[str, dict[str, float]]:
    """The demo's runs (unposed; posed + TTO; posed + TTO without the depth refinement) on
    procedural room ``seed``: test-view metrics."""
    from voxeltto.data.procedural import make_scene, make_trajectory, render_views
    from voxeltto.pipeline import ReconstructOptions, evaluate_views, reconstruct

    scene = make_scene(seed, "room")
    views = render_views(scene, make_trajectory(scene, 12, "video", *size, seed=seed))
    test_idx = [1, 4, 7, 10]
    inputs, test = views.select([i for i in range(12) if i not in test_idx]), views.select(test_idx)
    opts = ReconstructOptions(preset="tiny", tto_steps=tto_steps, progress=False)
    out = {}
    runs = (("unposed", False, None), ("posed", True, None), ("posed, no refine", True, False))
    for name, posed, refine in runs:
        v = inputs.select(list(range(len(inputs))))
        v.meta = {**inputs.meta, "has_cameras": posed}
        rec = reconstruct(v, replace(opts, depth_refine=refine), backend=backend)
        m, _, _ = evaluate_views(rec, test, input_cameras=None if posed else inputs.cameras)
        if posed:
            m["rot_before"] = rec.summary["tto"]["rot_err_deg"]["before"]
            m["rot_after"] = rec.summary["tto"]["rot_err_deg"]["after"]
        out[name] = m
    return out


@pytest.fixture(scope="module")
def backends():
    from voxeltto.build import bundled_weights
    from voxeltto.pipeline import load_backend

    if not bundled_weights("tiny").is_file():
        pytest.fail(f"the tiny preset's bundled weights are missing: {bundled_weights('tiny')}")
    torch.set_num_threads(1)
    return load_backend("tiny", None), load_backend("tiny", "random")


def test_bundled_weights_load_whole_model():
    from safetensors.torch import load_file

    from voxeltto.build import bundled_weights
    from voxeltto.model import VoxelTTO

    path = bundled_weights("tiny")
    assert path.stat().st_size <= 30 * 2**20
    sd = load_file(str(path))
    own = VoxelTTO.from_preset("tiny").state_dict()
    assert {k for k in sd if k.startswith("vfm.")} == {k for k in own if k.startswith("vfm.")}
    assert {k for k in sd if k.startswith("head.")} == {k for k in own if k.startswith("head.")}
    assert all(sd[k].shape == own[k].shape and torch.isfinite(sd[k]).all() for k in sd)


@pytest.mark.parametrize("seed", [2468, 97531])  # room scenes no training clip drew (random 31-bit seeds)
def test_demo_targets_on_unseen_scenes(backends, seed):
    trained, untrained = (_demo_runs(b, seed, size=(56, 84), tto_steps=20) for b in backends)
    print(f"seed {seed}: trained {trained}; untrained {untrained}")
    posed, unposed = trained["posed"], trained["unposed"]
    assert posed["PSNR"] >= PSNR_TARGET, posed
    assert posed["PSNR"] > unposed["PSNR"] + POSED_OVER_UNPOSED_DB, (posed, unposed)
    assert posed["AbsRel"] <= ABSREL_TARGET, posed
    assert posed["rot_before"] >= TTO_FACTOR_TARGET * posed["rot_after"], posed
    # the training is what does it: the same seeded model untrained is worse
    for key, margin in MARGINS_UNPOSED.items():
        assert unposed[key] > untrained["unposed"][key] + margin, (key, unposed, untrained["unposed"])
    # the VFM's own depth (lifted after the scale fit, before the photometric refinement, which
    # recovers much of even a random VFM's depth from the given cameras)
    own, own_untrained = trained["posed, no refine"], untrained["posed, no refine"]
    assert own["AbsRel"] < own_untrained["AbsRel"] - MARGIN_ABSREL_POSED, (own, own_untrained)
    assert posed["AbsRel"] < own["AbsRel"], (posed, own)  # and the refinement helps
    assert posed["rot_before"] < untrained["posed"]["rot_before"] - MARGIN_ROT_DEG


# --- issue 17: the trained head against its seeded initialisation -------------------------------

# Posed run, default route, depth refinement off, shaded procedural scenes at 112 px (the preset's
# size), 8 input + 8 held-out views, 20 TTO steps; the same VFM in both. Measured with the bundled
# weights (docs/demo_weights.md, "Head training"): room 2468 22.00 vs 21.14 dB (+0.86), object 97531
# 15.12 vs 14.75 dB (+0.37); over 20 unseen scenes +0.65 dB. The margin leaves room for float noise.
HEAD_SEEDS = ((2468, "room"), (97531, "object"))
HEAD_MARGIN_DB = 0.2  # trained minus seeded test-view PSNR, each seed


def _seeded_backend():
    """The bundled VFM with the head at its seeded initialisation (as load_backend builds it)."""
    from voxeltto.model import VoxelTTO
    from voxeltto.pipeline import load_backend

    backend = load_backend("tiny", None)
    torch.manual_seed(0)
    backend.model.head.load_state_dict(VoxelTTO.from_preset("tiny").head.state_dict())
    return backend


def _posed_psnr(backend, seed: int, kind: str) -> float:
    from voxeltto.data.procedural import make_scene, make_trajectory, render_views
    from voxeltto.pipeline import ReconstructOptions, evaluate_views, reconstruct

    scene = make_scene(seed, kind)
    views = render_views(scene, make_trajectory(scene, 16, "video", 112, 112, seed=seed), style="shaded")
    inputs, test = views.select(list(range(0, 16, 2))), views.select(list(range(1, 16, 2)))
    inputs.meta = {**inputs.meta, "has_cameras": True}
    opts = ReconstructOptions(preset="tiny", tto_steps=20, progress=False, depth_refine=False)
    m, _, _ = evaluate_views(reconstruct(inputs, opts, backend=backend), test)
    return float(m["PSNR"])


@pytest.mark.parametrize(("seed", "kind"), HEAD_SEEDS)
def test_trained_head_beats_its_seeded_initialisation(seed, kind):
    from voxeltto.pipeline import load_backend

    torch.set_num_threads(1)
    trained = _posed_psnr(load_backend("tiny", None), seed, kind)
    seeded = _posed_psnr(_seeded_backend(), seed, kind)
    print(f"{kind} {seed}: trained {trained:.2f} dB, seeded {seeded:.2f} dB")
    assert trained >= seeded + HEAD_MARGIN_DB, (trained, seeded)
