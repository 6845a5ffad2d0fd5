"""The TTO's own Adam (voxeltto.tto.adam) against torch.optim.Adam and its cosine scheduler."""

import math

import pytest
import torch

from voxeltto.tto.adam import Adam, cosine_lr


def _problem(seed):
    g = torch.Generator().manual_seed(seed)
    target = [torch.randn(7, 3, generator=g), torch.randn(16, generator=g)]
    params = [torch.randn(7, 3, generator=g).requires_grad_(), torch.randn(16, generator=g).requires_grad_()]
    return params, target


def _loss(params, target, step):
    # a non-quadratic loss whose gradient scale changes over the steps; the second tensor gets no
    # gradient on every third step (its state must not advance then)
    loss = ((params[0] - target[0]) ** 4).sum() * (1 + step)
    if step % 3 != 2:
        loss = loss + torch.sin(params[1] * target[1]).sum()
    return loss


def _run(opt_kind, steps, lr, cosine):
    params, target = _problem(0)
    if opt_kind == "torch":
        opt = torch.optim.Adam(params, lr=lr)
        sched = None
        if cosine:
            sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps, eta_min=0.1 * lr)
    else:
        opt = Adam(params, lr=lr)
    for step in range(steps):
        opt.zero_grad()
        _loss(params, target, step).backward()
        if opt_kind == "torch":
            opt.step()
            if sched is not None:
                sched.step()
        else:
            opt.step(cosine_lr(lr, step, steps, 0.1 * lr) if cosine else lr)
    return [p.detach() for p in params]


def test_adam_is_bit_identical_to_torch_with_a_constant_lr():
    ours, ref = _run("ours", 25, 4e-2, False), _run("torch", 25, 4e-2, False)
    assert not torch.equal(ours[0], _problem(0)[0][0].detach())  # it moved
    for a, b in zip(ours, ref):
        assert torch.equal(a, b)


def test_adam_with_the_cosine_schedule_matches_torch_to_rounding():
    ours, ref = _run("ours", 20, 4e-2, True), _run("torch", 20, 4e-2, True)
    for a, b in zip(ours, ref):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_cosine_lr_closed_form():
    assert cosine_lr(1.0, 0, 10, 0.1) == 1.0
    assert math.isclose(cosine_lr(1.0, 5, 10, 0.1), 0.55)
    assert math.isclose(cosine_lr(1.0, 10, 10, 0.1), 0.1)


def test_adam_rejects_bad_settings():
    p = torch.zeros(3, requires_grad=True)
    with pytest.raises(ValueError):
        Adam([p], lr=-1.0)
    with pytest.raises(ValueError):
        Adam([torch.zeros(3)], lr=1e-3)


def test_tto_does_not_import_the_dynamo_compiler(fresh_python):
    # the reason this Adam exists: torch.optim imports torch._dynamo (~2 s) on first use
    last = fresh_python(
        "import sys\n"
        "from test_tto_loop import images, orbit, tto_net\n"
        "from voxeltto.tto import TTOConfig, run_tto\n"
        "res = run_tto(tto_net(), images(3), orbit(3), cfg=TTOConfig(steps=3, progress=False))\n"
        "assert len(res.history) == 3, res.history\n"
        "print('dynamo' if 'torch._dynamo' in sys.modules else 'clean')\n")
    assert last == "clean"
