"""The project's one timer (core.timing.StageTimer): stages accumulate, finer times merge under a
parent, module groups are timed by hooks only while active, and take() resets."""

from __future__ import annotations

import time

import torch
from torch import nn

from voxeltto.core.timing import StageTimer, median_time


class Sleepy(nn.Module):
    def __init__(self, s: float) -> None:
        super().__init__()
        self.s = s

    def forward(self, x):
        time.sleep(self.s)
        return x


def test_stages_accumulate_and_merge():
    t = StageTimer()
    for _ in range(2):
        with t("a"):
            time.sleep(0.01)
    t.merge({"x": 0.5, "y": 0.25}, "a")
    t.merge(None, "b")
    assert 0.02 <= t.times["a"] < 0.5 and t.times["a.x"] == 0.5 and t.times["a.y"] == 0.25
    assert set(t.times) == {"a", "a.x", "a.y"} and t.rounded(1)["a.x"] == 0.5


def test_module_groups_are_timed_only_while_active():
    inner, outer = Sleepy(0.02), Sleepy(0.0)
    net = nn.Sequential(outer, inner)
    t = StageTimer(groups={"inner": [inner], "all": [net]})
    x = torch.zeros(1)
    net(x)  # not active: nothing recorded
    assert t.times == {}
    with t.active():
        net(x)
        net(x)
    got = t.take()
    assert 0.04 <= got["inner"] <= got["all"] < 1.0  # inclusive: the whole net holds its part
    assert t.times == {} and not net._forward_hooks and not net._forward_pre_hooks  # hooks removed
    net(x)
    assert t.times == {}


def test_median_time_warms_up_then_takes_the_median():
    calls = []
    assert median_time(lambda: calls.append(1), 3) >= 0.0 and len(calls) == 4
