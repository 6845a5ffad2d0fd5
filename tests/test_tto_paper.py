"""The paper's TTO route (``TTOConfig.preset("paper")``): each loss against a hand computation on
hand-made poses, the adapted block indices per VFM depth, the preset's fields, the default config
pinned to literals, and a short run of the paper route on a tiny random model."""

from __future__ import annotations

import math

import pytest
import torch

from test_tto_loop import images, orbit, tto_net
from voxeltto.core.cameras import intrinsics_matrix
from voxeltto.core.config import ConfigError
from voxeltto.core.geometry import Sim3, make_w2c, quat_to_rotmat
from voxeltto.tto import TTOConfig, run_tto
from voxeltto.tto.config import PAPER_CHOICES
from voxeltto.tto.losses import intrinsics_loss, rotation_loss, tto_loss
from voxeltto.vfm.config import DA3Config
from voxeltto.vfm.lora import count_lora_params_for, lora_block_ids

HW = (28, 42)
D = torch.float64


def smooth_l1(d: float, beta: float) -> float:
    """SmoothL1 of one difference, written out (not torch's)."""
    d = abs(d)
    return 0.5 * d * d / beta if d < beta else d - 0.5 * beta


def rot(axis: str, deg: float) -> torch.Tensor:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    m = {"x": [[1, 0, 0], [0, c, -s], [0, s, c]], "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
         "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[axis]
    return torch.tensor(m, dtype=D)


def w2c_from(Rs, centres) -> torch.Tensor:
    """(M, 4, 4) w2c from rotations and camera centres (t = -R c)."""
    R = torch.stack(Rs)
    c = torch.tensor(centres, dtype=D)
    return make_w2c(R, -(R @ c[..., None])[..., 0])


def K_of(fx, fy, cx, cy, m=3) -> torch.Tensor:
    full = lambda v: torch.full((m,), float(v), dtype=D)  # noqa: E731
    return intrinsics_matrix(full(fx), full(fy), full(cx), full(cy))


def some_sim3(s=3.5) -> Sim3:
    return Sim3(torch.tensor(s, dtype=D), quat_to_rotmat(torch.tensor([0.8, -0.3, 0.4, 0.2], dtype=D)),
                torch.tensor([1.0, -2.0, 0.5], dtype=D))


PAPER = TTOConfig.preset("paper")


# -- losses by hand --------------------------------------------------------------------------------------


def test_trace_rotation_loss_is_2_minus_2cos_per_view_and_equals_chordal():
    """(1/2M) sum (3 - tr(R_p^T R_g)) with relative angles 0, 60, 90 deg: (0 + 1 + 2) / 6 = 0.5."""
    Rw = quat_to_rotmat(torch.tensor([0.3, 0.5, -0.2, 0.7], dtype=D))  # a world rotation of the prediction
    pred = w2c_from([Rw, rot("z", 60) @ Rw, rot("x", 90) @ Rw], [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    Rg = quat_to_rotmat(torch.tensor([0.9, 0.1, 0.2, -0.3], dtype=D))
    gt = w2c_from([Rg, Rg, Rg], [[0, 0, 0], [1, 0, 0], [0, 1, 0]])  # relative rotations: identity
    angles = [0.0, math.pi / 3, math.pi / 2]
    want = sum(2 - 2 * math.cos(a) for a in angles) / (2 * 3)
    assert want == pytest.approx(0.5, abs=1e-15)
    _, parts = tto_loss(pred, K_of(50, 50, 21, 14), gt, None, HW, PAPER)
    assert parts["rot"] == pytest.approx(want, abs=1e-12)
    # the default is this loss too; the opt-in geodesic form gives the mean angle in radians
    _, dparts = tto_loss(pred, K_of(50, 50, 21, 14), gt, None, HW, TTOConfig())
    assert dparts["rot"] == pytest.approx(want, abs=1e-12)
    _, aparts = tto_loss(pred, K_of(50, 50, 21, 14), gt, None, HW, TTOConfig(rot_loss="angle"))
    assert aparts["rot"] == pytest.approx((0 + math.pi / 3 + math.pi / 2) / 3, abs=1e-9)
    # "chordal" is this loss: also (1/4M) sum ||R_p - R_g||_F^2
    Rp, Rq = torch.stack([rot("z", 60), rot("y", -25)]), torch.stack([torch.eye(3, dtype=D), rot("x", 10)])
    assert float(rotation_loss(Rp, Rq)) == pytest.approx(float(((Rp - Rq) ** 2).sum() / (4 * 2)), abs=1e-14)


def _trans_case():
    """Hand-made poses: given centres 0, (2,0,0), (0,0,4) (mean norm 2), all R = I; predicted
    centres 0, (3,0,0), (0,0,3) (mean norm 2), camera 1 turned 90 deg about z."""
    gt = w2c_from([torch.eye(3, dtype=D)] * 3, [[0, 0, 0], [2, 0, 0], [0, 0, 4]])
    eye = torch.eye(3, dtype=D)
    pred = w2c_from([eye, rot("z", 90), eye], [[0, 0, 0], [3, 0, 0], [0, 0, 3]])
    return pred, gt


def test_translation_loss_translations_and_centres_by_hand():
    pred, gt = _trans_case()
    # normalised given centres (1,0,0), (0,0,2); w2c translations -c: (-1,0,0), (0,0,-2)
    # normalised predicted centres (1.5,0,0), (0,0,1.5); t = -R c: (0,-1.5,0), (0,0,-1.5)
    d_trans = [0, 0, 0, 0 - (-1), -1.5 - 0, 0, 0, 0, -1.5 - (-2)]
    d_centres = [0, 0, 0, 1.5 - 1, 0, 0, 0, 0, 1.5 - 2]
    K = K_of(50, 50, 21, 14)
    cases = [(PAPER, d_trans), (TTOConfig(), d_centres), (TTOConfig(trans_target="translations"), d_trans),
             (PAPER.replace(trans_target="centres"), d_centres)]
    for cfg, diffs in cases:
        want = sum(smooth_l1(d, cfg.beta_t) for d in diffs) / 9
        _, parts = tto_loss(pred, K, gt, None, HW, cfg)
        assert parts["trans"] == pytest.approx(want, abs=1e-12), (cfg.trans_target, cfg.beta_t)
        # each set over its own mean norm: a Sim(3) of either world changes nothing
        _, moved = tto_loss(some_sim3(0.2).apply_w2c(pred), K, some_sim3(7.0).apply_w2c(gt), None, HW, cfg)
        assert moved["trans"] == pytest.approx(want, abs=1e-12)
    # the paper's numbers: beta 1 -> (0.5 + 1.0 + 0.125) / 9
    assert sum(smooth_l1(d, 1.0) for d in d_trans) / 9 == pytest.approx(1.625 / 9, abs=1e-15)


def test_translation_target_matters_only_with_rotation_error():
    """With every relative rotation the identity, t = -c in both sets: both targets give the same value
    (the difference between them in the case above comes from camera 1's rotation error)."""
    gt = w2c_from([torch.eye(3, dtype=D)] * 3, [[0, 0, 0], [2, 0, 0], [0, 0, 4]])
    pred = w2c_from([torch.eye(3, dtype=D)] * 3, [[0, 0, 0], [3, 0, 0], [0, 0, 3]])
    K = K_of(50, 50, 21, 14)
    _, a = tto_loss(pred, K, gt, None, HW, PAPER)
    _, b = tto_loss(pred, K, gt, None, HW, PAPER.replace(trans_target="centres"))
    assert a["trans"] == pytest.approx(b["trans"], abs=1e-14) and a["trans"] > 0.01


def test_intrinsics_loss_pixels_and_normalised_by_hand():
    Kp, Kg = K_of(50, 55, 21, 14), K_of(50.5, 53, 20, 14)
    d_px = [50 - 50.5, 55 - 53, 21 - 20, 0.0]
    want_px = sum(smooth_l1(d, 1.0) for d in d_px) / 4  # (0.125 + 1.5 + 0.5 + 0) / 4 per view
    assert want_px == pytest.approx(2.125 / 4, abs=1e-15)
    assert float(intrinsics_loss(Kp, Kg, HW, beta=1.0, units="pixels")) == pytest.approx(want_px, abs=1e-12)
    H, W = HW
    d_n = [-0.5 / W, 2 / H, 1 / W, 0.0]
    want_n = sum(smooth_l1(d, 0.01) for d in d_n) / 4
    assert float(intrinsics_loss(Kp, Kg, HW)) == pytest.approx(want_n, abs=1e-14)
    # the raw-pixel term scales with the resolution, the normalised one does not
    assert float(intrinsics_loss(2 * Kp, 2 * Kg, (2 * H, 2 * W))) == pytest.approx(want_n, abs=1e-14)
    assert float(intrinsics_loss(2 * Kp, 2 * Kg, HW, beta=1.0, units="pixels")) > 1.9 * want_px
    with pytest.raises(ValueError, match="units"):
        intrinsics_loss(Kp, Kg, HW, units="mm")


def test_paper_total_loss_by_hand():
    """L = lambda_pose (L_rot + w_t L_trans) + lambda_K L_K, all three parts by hand."""
    pred, gt = _trans_case()
    Kp, Kg = K_of(50, 55, 21, 14), K_of(50.5, 53, 20, 14)
    rot_ = (0 + (2 - 2 * math.cos(math.pi / 2)) + 0) / 6  # camera 1 off by 90 deg
    trans = 1.625 / 9
    k = 2.125 / 4
    loss, parts = tto_loss(pred, Kp, gt, Kg, HW, PAPER)
    assert parts["rot"] == pytest.approx(rot_, abs=1e-12)
    assert parts["trans"] == pytest.approx(trans, abs=1e-12)
    assert parts["K"] == pytest.approx(k, abs=1e-12)
    want = PAPER.lambda_pose * (rot_ + PAPER.w_t * trans) + PAPER.lambda_K * k
    assert float(loss) == pytest.approx(want, abs=1e-12)


# -- LoRA placement -----------------------------------------------------------------------------------------


def test_lora_block_indices_giant():
    g = DA3Config.preset("da3-giant")
    assert (g.depth, g.alt_start) == (40, 13)
    alt, paper = lora_block_ids(g, "alternating"), lora_block_ids(g, "paper")
    assert alt == list(range(13, 40)) and len(alt) == 27
    assert paper == list(range(12, 40)) and len(paper) == 28
    # "layers 13-40 of 40" 1-based = 0-based 12..39: the one extra block is the last per-view one
    assert set(paper) - set(alt) == {12} and 12 not in g.global_blocks and g.global_blocks[0] == 13
    assert TTOConfig().adapted_blocks(g) == alt and PAPER.adapted_blocks(g) == paper
    assert count_lora_params_for(g, 8, paper) == 28 * 4 * 8 * 1536
    # explicit blocks win over the named placement
    assert PAPER.replace(blocks=[13, 15]).adapted_blocks(g) == [13, 15]


@pytest.mark.parametrize("preset,alt,paper", [
    ("da3-small", list(range(4, 12)), list(range(3, 12))),
    ("da3-base", list(range(4, 12)), list(range(3, 12))),
    ("da3-large", list(range(8, 24)), list(range(7, 24))),
])
def test_lora_block_indices_other_presets(preset, alt, paper):
    c = DA3Config.preset(preset)
    assert lora_block_ids(c) == alt and lora_block_ids(c, "paper") == paper
    assert TTOConfig().adapted_blocks(c) == alt and PAPER.adapted_blocks(c) == paper


def test_lora_block_indices_small_configs():
    tiny = DA3Config(name="vits", embed_dim=64, depth=6, num_heads=2, alt_start=2, qknorm_start=2,
                     rope_start=2, out_layers=[2, 3, 4, 5], head_features=16,
                     head_out_channels=[8, 16, 32, 32])
    assert lora_block_ids(tiny) == [2, 3, 4, 5] and lora_block_ids(tiny, "paper") == [1, 2, 3, 4, 5]
    zero = tiny.replace(alt_start=0, qknorm_start=0, rope_start=0)
    assert lora_block_ids(zero, "paper") == list(range(6))  # nothing before block 0
    with pytest.raises(ValueError, match="policy"):
        lora_block_ids(tiny, "global")


# -- configs -------------------------------------------------------------------------------------------------


DEFAULTS = {
    "steps": 20, "lr": 1e-3, "rank": 8, "alpha": None, "lora_init": "random", "train_A": True,
    "blocks": None, "lora_layers": "alternating", "rot_loss": "chordal", "trans_target": "centres",
    "lambda_pose": 1.0, "w_t": 1.0, "lambda_K": 0.1, "beta_t": 0.1, "beta_K": 0.01,
    "intrinsics_units": "normalised", "schedule": "constant", "keep_best": True, "early_stop_loss": 0.0,
    "early_stop_patience": 0, "ref_view_strategy": "first", "seed": 0, "progress": True,
    "lift_cameras": "given", "scale_fit": "rgb", "scale_span": 32.0, "scale_per_view": True,
    "depth_refine": False, "refine_span": 1.5, "refine_steps": 41, "refine_window": 3, "refine_smooth": 5,
    "free_space": False, "free_space_tau": 0.05, "free_space_views": 1,
}


def test_default_config_unchanged():
    assert TTOConfig().to_dict() == DEFAULTS
    assert TTOConfig.preset("default") == TTOConfig()


def test_paper_preset_fields():
    assert "paper" in TTOConfig.presets()
    p = TTOConfig.preset("paper").to_dict()
    want = dict(DEFAULTS, trans_target="translations", beta_t=1.0,
                intrinsics_units="pixels", beta_K=1.0, lora_layers="paper", keep_best=False,
                lift_cameras="predicted", scale_fit="none", scale_per_view=False, depth_refine=False,
                free_space=False, lora_init="random", train_A=True)
    assert p == want
    assert {k: p[k] for k in PAPER_CHOICES} == PAPER_CHOICES
    assert p["steps"] == 20 and p["blocks"] is None  # the paper's budget; placement by lora_layers
    assert TTOConfig.from_yaml(PAPER.to_yaml()) == PAPER


@pytest.mark.parametrize("field", ["lora_layers", "trans_target", "intrinsics_units"])
def test_new_choice_fields_reject_unknown_values(field):
    with pytest.raises(ConfigError, match=field):
        TTOConfig(**{field: "nope"})
    with pytest.raises(ConfigError, match="nope"):
        TTOConfig.from_dict({field: "nope"})


# -- the paper route runs -----------------------------------------------------------------------------------


def test_paper_route_runs_on_a_tiny_model():
    torch.manual_seed(0)
    net = tto_net()
    n = 4
    x = images(n)
    cams = orbit(n)
    cfg = TTOConfig.preset("paper").replace(steps=8, lr=1e-2, progress=False)
    res = run_tto(net, x, cams, cfg=cfg)
    assert res.skipped is None and len(res.history) == 8
    assert all(math.isfinite(r["loss"]) for r in res.history)
    assert res.history[-1]["loss"] < res.history[0]["loss"]
    # the paper's placement on this 6-block VFM (alt_start 2): 1..5, the per-view block 1 trained too
    assert res.adapters.block_ids == [1, 2, 3, 4, 5]
    assert float(res.adapters.layers["1"].B_q.detach().abs().max()) > 0
    # the head lifts the adapted predicted cameras and depth: no given cameras, no scale fit or refinement
    cams_lift, depth_lift = res.lift_inputs()
    assert torch.equal(cams_lift.w2c, res.cameras_user.w2c) and torch.equal(depth_lift, res.depth_user)
    assert not torch.allclose(cams_lift.w2c, cams.w2c, atol=1e-3)
    assert res.scale_fit is None and res.depth_refine is None and res.lift_mask is None
